"""``run.rl_demo_perturb``: the expert demos of perturbed cells that an experiment's RL arms clone
beside PPO (``rl.demo_loss``), collected once per cell as cached stages."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from savla.errors import SavlaError
from savla.experiments.config import load_experiment

ROOT = Path(__file__).resolve().parents[2]
FEW_SHOT = str(ROOT / "configs" / "experiments" / "scan_few_shot.yaml")


def test_cells_and_episode_count_go_together_and_cells_are_checked() -> None:
    with pytest.raises(SavlaError, match="go together"):
        load_experiment(FEW_SHOT, "smoke", ["run.rl_demo_perturb=[robot_init:3]"])
    with pytest.raises(SavlaError, match="go together"):
        load_experiment(FEW_SHOT, "smoke", ["run.rl_demo_episodes=2"])
    with pytest.raises(SavlaError):
        load_experiment(FEW_SHOT, "smoke", ["run.rl_demo_perturb=[robot_init:9]", "run.rl_demo_episodes=2"])
    cfg = load_experiment(FEW_SHOT, "smoke", ["run.rl_demo_perturb=[robot_init:3]", "run.rl_demo_episodes=1",
                                              "run.rl.demo_loss.coef=0.1"])  # coef without files resolves: the run fills them in
    from savla.experiments.pipeline import rl_config

    assert rl_config(cfg, cfg.arms[0], 0).demo_loss.enabled


def test_each_cell_is_collected_once_under_its_perturbation(tmp_path: Path) -> None:
    from savla.data.hdf5 import inspect_demos
    from savla.experiments.cache import Stages
    from savla.experiments.pipeline import rl_demo_files

    cfg = load_experiment(FEW_SHOT, "smoke", ["run.rl_demo_perturb=[robot_init:3, camera:2]", "run.rl_demo_episodes=1"])
    stages = Stages(tmp_path / "stages")
    files = rl_demo_files(cfg, stages)
    assert len(files) == 2 and all(Path(f).is_file() for f in files)
    infos = [inspect_demos(f) for f in files]
    assert [i.env_args.get("perturb") or i.problem_info.get("perturb") for i in infos] == ["robot_init:3", "camera:2"]
    again = Stages(tmp_path / "stages")  # a later run finds them
    assert rl_demo_files(cfg, again) == files and set(again.reused) == {"rl_demos_robot_init:3", "rl_demos_camera:2"}


def test_training_start_demos_need_cells_and_fractions_not_an_episode_count() -> None:
    with pytest.raises(SavlaError, match="not rl_demo_episodes"):
        load_experiment(FEW_SHOT, "smoke", ["run.rl_demo_from=training_starts", "run.rl_demo_perturb=[camera:3]", "run.rl_demo_episodes=2"])
    with pytest.raises(SavlaError, match="not rl_demo_episodes"):
        load_experiment(FEW_SHOT, "smoke", ["run.rl_demo_from=training_starts"])
    with pytest.raises(SavlaError, match=r"rl_demo_fractions must be in \(0, 1\]"):
        load_experiment(FEW_SHOT, "smoke", ["run.rl_demo_from=training_starts", "run.rl_demo_perturb=[camera:3]", "run.rl_demo_fractions=[0]"])
    with pytest.raises(SavlaError, match="camera / robot_init cells only"):
        load_experiment(FEW_SHOT, "smoke", ["run.rl_demo_from=training_starts", "run.rl_demo_perturb=[layout:3]",
                                            "run.rl_demo_fractions=[0.5, 1.0]"])
    with pytest.raises(SavlaError, match="must be one of"):
        load_experiment(FEW_SHOT, "smoke", ["run.rl_demo_from=elsewhere", "run.rl_demo_perturb=[camera:3]"])


def test_training_start_demos_start_where_the_rl_training_starts_do(tmp_path: Path) -> None:
    from savla import envs
    from savla.data.hdf5 import inspect_demos, read_demos
    from savla.experiments.cache import Stages
    from savla.experiments.pipeline import rl_config, rl_demo_files
    from savla.rl.trainer import training_specs

    cfg = load_experiment(FEW_SHOT, "smoke", ["run.rl_demo_from=training_starts", "run.rl_demo_perturb=[camera:3]",
                                              "run.rl_demo_fractions=[0.5, 1.0]", "run.rl.demo_loss.coef=0.1"])
    rl_cfg = rl_config(cfg, cfg.arms[0], 0)
    with pytest.raises(SavlaError, match="needs the RL arm's config"):
        rl_demo_files(cfg, Stages(tmp_path / "stages"))
    stages = Stages(tmp_path / "stages")
    (file,) = rl_demo_files(cfg, stages, rl_cfg)
    starts = [s for s in training_specs(rl_cfg.rollout) if s.perturb == "camera:3"]
    info = inspect_demos(file)
    assert info.env_args["starts"] == 2 * len(starts) and info.env_args["perturb"] == "camera:3"
    episodes = read_demos(file)
    assert 1 <= len(episodes) <= 2 * len(starts)
    # the first demo begins at the first training start played at half its offset
    env = envs.make_env(starts[0].task, perturb="camera:3", image_size=cfg.image_size)
    try:
        half = dataclasses.replace(starts[0], scale=0.5)
        obs, _ = env.reset(**half.reset_kwargs())
        whole, _ = env.reset(**starts[0].reset_kwargs())
    finally:
        env.close()
    first = episodes[0]
    np.testing.assert_array_equal(first.agentview[0], obs["agentview"])
    assert not np.array_equal(obs["agentview"], whole["agentview"])  # the fraction moved the camera
    again = Stages(tmp_path / "stages")
    assert rl_demo_files(cfg, again, rl_cfg) == [file] and set(again.reused) == {"rl_demos_camera:3"}
