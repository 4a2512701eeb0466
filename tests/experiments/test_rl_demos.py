"""``run.rl_demo_perturb``: the expert demos of perturbed cells that an experiment's RL arms clone
beside PPO (``rl.demo_loss``), collected once per cell as cached stages."""

from __future__ import annotations

from pathlib import Path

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
