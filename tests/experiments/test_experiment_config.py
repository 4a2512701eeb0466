"""Experiment configs: every committed experiment resolves at both scales; typos are errors."""

from pathlib import Path

import pytest

from savla.errors import SavlaError
from savla.experiments.config import SCALES, load_experiment

ROOT = Path(__file__).resolve().parents[2]
NAMES = ["rq1_fusion_zero_shot", "rq2_reward_density", "rq3_scan", "ablation", "noise_comparison", "scan_few_shot", "rl_sanity"]
METHOD_TABLES = [n for n in NAMES if n != "rl_sanity"]  # their full scale is the method's protocol


def _path(name: str) -> str:
    return str(ROOT / "configs" / "experiments" / f"{name}.yaml")


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("scale", SCALES)
def test_every_experiment_resolves_at_every_scale(name, scale):
    from savla.experiments.pipeline import rl_config

    cfg = load_experiment(_path(name), scale)
    assert cfg.name == name and cfg.scale == scale and cfg.arms
    for arm in cfg.arms:  # every arm's RL config resolves too (presets exist, overrides are known keys)
        rl = rl_config(cfg, arm, cfg.run.seeds[0])
        assert rl.seed == cfg.run.seeds[0]
    if scale == "full" and name in METHOD_TABLES:  # the method's protocol
        ev = cfg.run.eval
        assert (ev.num_envs, ev.epochs, ev.max_steps, len(cfg.run.seeds)) == (80, 5, 240, 2)
        rl_arm = next((a for a in cfg.arms if a.rl_preset), None)
        if rl_arm is not None:
            rl = rl_config(cfg, rl_arm, 0)
            assert (rl.rollout.num_envs, rl.rollout.max_steps, rl.iterations) == (64, 240, 100)
            assert rl.rollout.train_subset == 3


def test_quick_is_smaller_than_full():
    quick, full = load_experiment(_path("ablation"), "quick"), load_experiment(_path("ablation"), "full")
    assert quick.run.eval.num_envs < full.run.eval.num_envs
    assert 0 < len(quick.run.tasks) < 12 and full.run.tasks == []


def test_overrides_reach_the_resolved_config():
    cfg = load_experiment(_path("ablation"), "quick", ["fused_sft_checkpoint=some/ckpt", "run.seeds=[3]", "run.eval.epochs=2"])
    assert cfg.fused_sft_checkpoint == "some/ckpt" and cfg.run.seeds == [3] and cfg.run.eval.epochs == 2
    assert cfg.run.eval.num_envs == 2  # a partial override keeps the scale's other values


def _write(tmp_path, text: str) -> str:
    p = tmp_path / "exp.yaml"
    p.write_text(text)
    return str(p)


GOOD = """
arms: [{name: a, policy: plain}]
scales:
  quick: {seeds: [0]}
  full: {seeds: [0, 1]}
"""


def test_unknown_keys_are_errors_at_every_level(tmp_path):
    assert load_experiment(_write(tmp_path, GOOD), "full").run.seeds == [0, 1]
    with pytest.raises(SavlaError, match="unknown config key 'colour'"):
        load_experiment(_write(tmp_path, "colour: red\n" + GOOD), "quick")
    with pytest.raises(SavlaError, match="unknown config key 'arms.rl_preest'"):
        load_experiment(_write(tmp_path, GOOD.replace("policy: plain", "rl_preest: x")), "quick")
    # a typo in the scale that is not run still fails
    with pytest.raises(SavlaError, match="unknown config key 'scales.full.sedes'"):
        load_experiment(_write(tmp_path, GOOD.replace("full: {seeds", "full: {sedes")), "quick")
    with pytest.raises(SavlaError, match="unknown config key 'run.eval.epoch'"):
        load_experiment(_write(tmp_path, GOOD), "quick", ["run.eval.epoch=2"])
    with pytest.raises(SavlaError, match="'scale' cannot be overridden"):
        load_experiment(_write(tmp_path, GOOD), "quick", ["scale=full"])
    with pytest.raises(SavlaError, match="no scale 'huge'"):
        load_experiment(_write(tmp_path, GOOD), "huge")
    with pytest.raises(SavlaError, match="no experiment 'rq9'"):
        load_experiment("rq9", "quick")
    with pytest.raises(SavlaError, match="arm names must be distinct"):
        load_experiment(_write(tmp_path, GOOD.replace("[{name: a, policy: plain}]", "[{name: a}, {name: a}]")), "quick")


def test_sampled_final_evaluations_need_an_rl_run_on_every_arm():
    with pytest.raises(SavlaError, match="arm 'SFT \\(no fusion\\)' has no rl_preset"):
        load_experiment(_path("rq1_fusion_zero_shot"), "quick", ["run.eval.noise=policy"])
    with pytest.raises(SavlaError, match=r"must be one of \['ode', 'policy'\]"):
        load_experiment(_path("rq3_scan"), "quick", ["run.eval.noise=sde"])
    assert load_experiment(_path("rq3_scan"), "quick", ["run.eval.noise=policy"]).run.eval.noise == "policy"


def test_diffs_are_typed_mappings_checked_at_load(tmp_path):
    from savla.experiments.pipeline import rl_config, sft_config

    cfg = load_experiment(_path("rl_sanity"), "quick", ["run.rl.iterations=30", "run.rl.ppo.lr_policy=2e-5", "run.sft.steps=9"])
    rl = rl_config(cfg, cfg.arms[0], 0)
    assert (rl.iterations, rl.ppo.lr_policy, rl.seed) == (30, 2e-5, 0)
    assert (rl.rollout.num_envs, rl.rollout.perturb, rl.noise.scan_steps) == (48, ["none"], 20)  # the scale's other values stay
    sft = sft_config(cfg, "fused", "enc/final")
    assert (sft.steps, sft.batch_size, sft.policy.fusion, sft.policy.spatial_checkpoint) == (9, 32, "on", "enc/final")
    arm = GOOD.replace("policy: plain", "rl_preset: configs/rl/sde_sparse.yaml, rl: {rollout: {num_envs: 3}}")
    cfg = load_experiment(_write(tmp_path, arm), "quick", ["run.rl.rollout.num_envs=5", "run.rl.iterations=4"])
    rl = rl_config(cfg, cfg.arms[0], 0)
    assert (rl.rollout.num_envs, rl.iterations) == (3, 4)  # the arm's diff is applied after the scale's


@pytest.mark.parametrize(
    "yaml_edit, overrides, match",
    [
        (("full: {seeds: [0, 1]", "full: {seeds: [0, 1], rl: {iterationz: 2}"), [], "unknown config key 'scales.full.rl.iterationz'"),
        (("quick: {seeds: [0]", "quick: {seeds: [0], spatial: {data: {train_sample: 2}}"), [],
         "unknown config key 'scales.quick.spatial.data.train_sample'"),
        (("policy: plain", "rl_preset: configs/rl/sde_sparse.yaml, rl: {ppo: {clip: 1}}"), [], "unknown config key 'arms.rl.ppo.clip'"),
        (None, ["run.rl.rollout.num_envz=2"], "unknown config key 'run.rl.rollout.num_envz'"),
        (None, ["run.sft.steps=many"], "'run.sft.steps' must be an integer"),
        (None, ["run.rl_overrides=[iterations=2]"], "unknown config key 'run.rl_overrides'"),
        (None, ["run.rl=[iterations=2]"], "'run.rl' must be a mapping"),
        # a value the arm's RL config rejects fails at load, before any SFT stage runs
        (("policy: plain", "rl_preset: configs/rl/sde_sparse.yaml"), ["run.rl.iterations=0"], "iterations must be >= 1"),
    ],
)
def test_a_bad_diff_is_a_one_line_error_at_load(tmp_path, yaml_edit, overrides, match):
    text = GOOD.replace(*yaml_edit) if yaml_edit else GOOD
    with pytest.raises(SavlaError, match=match) as err:
        load_experiment(_write(tmp_path, text), "quick", overrides)
    assert "\n" not in str(err.value)


def _without(d: dict, *keys: str) -> dict:
    return {k: v for k, v in d.items() if k not in keys}


def test_the_long_scales_run_the_480_iteration_recipe_of_the_quickstart():
    """rl_sanity's and scan_few_shot's long scales train exactly the RL of configs/quickstart/rl_480.yaml
    (the recipe that met "RL where success exists"), apart from what each experiment fixes: the seed,
    TensorBoard, and for scan_few_shot the perturbed training cells and the robot_init curriculum."""
    from savla import config as config_lib
    from savla.experiments.pipeline import rl_config
    from savla.experiments.quickstart import QuickstartConfig
    from savla.experiments.quickstart import rl_config as quickstart_rl_config

    recipe = config_lib.to_dict(quickstart_rl_config(config_lib.resolve(QuickstartConfig, ROOT / "configs/quickstart/rl_480.yaml")))
    sanity = load_experiment(_path("rl_sanity"), "long")
    a = config_lib.to_dict(rl_config(sanity, sanity.arms[0], 0))
    assert _without(a, "seed", "tensorboard") == _without(recipe, "seed", "tensorboard")

    few = load_experiment(_path("scan_few_shot"), "long")
    b = config_lib.to_dict(rl_config(few, few.arms[0], 0))
    assert b["rollout"]["perturb"] == ["none", "camera:3", "robot_init:3", "layout:3"] and b["rollout"]["train_subset"] == 3
    assert b["rollout"]["curriculum"]["families"] == ["robot_init"] and recipe["rollout"]["curriculum"]["families"] == []
    b["rollout"].update(perturb=recipe["rollout"]["perturb"], train_subset=recipe["rollout"]["train_subset"],
                        curriculum=recipe["rollout"]["curriculum"])
    assert _without(b, "seed", "tensorboard") == _without(recipe, "seed", "tensorboard")
    assert few.run.eval.samples_per_cell * len(few.run.tasks) * 10 >= 240  # camera and robot_init levels 1-5


def test_the_480_iteration_rl_preset_is_the_quickstart_recipe():
    """configs/rl/scan_dense_480.yaml trains what configs/quickstart/rl_480.yaml does, apart from the
    training starts the quickstart pins (its tasks, unperturbed, 12 per task)."""
    from savla import config as config_lib
    from savla.experiments.quickstart import QuickstartConfig
    from savla.experiments.quickstart import rl_config as quickstart_rl_config
    from savla.rl.config import RLConfig

    recipe = config_lib.to_dict(quickstart_rl_config(config_lib.resolve(QuickstartConfig, ROOT / "configs/quickstart/rl_480.yaml")))
    preset = config_lib.to_dict(config_lib.resolve(RLConfig, ROOT / "configs/rl/scan_dense_480.yaml", diffs=[
        {"rollout": {k: recipe["rollout"][k] for k in ("tasks", "perturb", "train_subset")}}]))
    assert preset == recipe
