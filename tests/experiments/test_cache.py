"""A finished stage is reused for the same payload and rerun for a different one."""

from pathlib import Path

from savla.experiments.cache import config_hash, run_stage


def test_stage_reused_only_for_same_payload(tmp_path):
    calls = []

    def fn(folder):
        calls.append(folder)
        (folder / "artefact.txt").write_text("x")
        return {"value": len(calls)}

    f1, r1, reused1 = run_stage(tmp_path, "demo", {"a": 1, "b": 2}, fn)
    f2, r2, reused2 = run_stage(tmp_path, "demo", {"b": 2, "a": 1}, fn)
    f3, r3, reused3 = run_stage(tmp_path, "demo", {"a": 2, "b": 2}, fn)
    assert (reused1, reused2, reused3) == (False, True, False)
    assert f1 == f2 != f3 and r1 == r2 == {"value": 1} and r3 == {"value": 2}
    assert len(calls) == 2


def test_interrupted_stage_runs_again(tmp_path):
    def boom(folder):
        raise RuntimeError("killed")

    try:
        run_stage(tmp_path, "s", {"x": 1}, boom)
    except RuntimeError:
        pass
    _, result, reused = run_stage(tmp_path, "s", {"x": 1}, lambda folder: {"ok": True})
    assert result == {"ok": True} and not reused
    assert config_hash({"x": 1}) == config_hash({"x": 1})


def test_evaluation_key_tells_a_pinned_start_from_a_drawn_one():
    from savla.envs.eval_sets import EpisodeSpec
    from savla.experiments.pipeline import specs_key

    drawn = [EpisodeSpec("left-cube-plate", "camera", 3, 7), EpisodeSpec("left-cube-plate", "none", 0, 8)]
    pinned = [s.pinned() for s in drawn]
    assert specs_key(drawn) == specs_key(list(reversed(drawn)))
    assert specs_key(pinned) != specs_key(drawn)
    assert specs_key(pinned) != specs_key([EpisodeSpec("left-cube-plate", "camera", 3, 7, env_seed=1), pinned[1]])


def test_reused_stage_reports_the_time_it_was_computed_in(tmp_path):
    import json
    import time

    from savla.experiments.cache import Stages

    def slow(folder):
        time.sleep(0.3)
        return {"ok": True}

    first = Stages(tmp_path)
    folder, _ = first("s", "label", {"x": 1}, slow)
    assert first.reused == [] and first.computed["label"] >= 0.3
    recorded = json.loads((folder / "stage.json").read_text())["wall_s"]
    second = Stages(tmp_path)
    second("s", "label", {"x": 1}, slow)
    assert second.reused == ["label"]
    assert second.computed["label"] == recorded == first.computed["label"]
    assert second.timings["label"] < 0.3  # this run only looked it up


def test_evaluations_side_by_side_play_the_episodes_of_playing_them_in_turn(tmp_path):
    """Two evaluations in their own spawned processes (one reused pool) give every episode of the
    same two played in turn in this process; a finished one, or one asked for twice, is played once."""
    import functools
    import json

    from savla.eval.runner import EvalConfig
    from savla.experiments.cache import StageCall, Stages
    from savla.experiments.pipeline import evaluate_into
    from savla.models.checkpoint import save_policy
    from savla.models.policy import FlowMatchingPolicy, PolicyConfig

    pcfg = PolicyConfig(vision="vit", vit_width=32, vit_depth=1, width=32, heads=2, prefix_depth=1, expert_depth=1,
                        max_lang_tokens=8, fusion_heads=2)
    ckpt = str(save_policy(FlowMatchingPolicy(pcfg), tmp_path / "policy"))

    def calls() -> list[StageCall]:
        out = []
        for seed in (0, 1):
            ev = EvalConfig(checkpoint=ckpt, tasks=["left-cube-plate"], perturb="camera:2", samples_per_cell=2, seeds=[seed],
                            num_envs=1, max_steps=6, videos=0, out_dir="(stage)")
            out.append(StageCall("eval", "eval", {"seed": seed}, functools.partial(evaluate_into, ev, exclude=[], specs=None)))
        return out

    side, turn = Stages(tmp_path / "side"), Stages(tmp_path / "turn")
    try:
        played = side.side_by_side([*calls(), calls()[0]], workers=2)  # the first asked for twice: played once
        again = side.side_by_side(calls(), workers=2)  # both finished: looked up here
    finally:
        side.close()
    in_turn = turn.side_by_side(calls(), workers=1)
    assert played[2][0] == played[0][0]
    for (a, _), (b, _), (c, _) in zip(played[:2], again, in_turn, strict=True):
        episodes = [json.loads((f / "eval.json").read_text())["episodes"] for f in (a, b, c)]
        assert a == b and episodes[0] == episodes[2] and len(next(iter(episodes[0].values()))) == 2
    assert side.ran == {"eval"} and len(list((tmp_path / "side" / "eval").iterdir())) == 2


def test_a_moved_stage_root_reuses_its_stages_and_reads_them_where_they_are(tmp_path):
    import shutil

    calls = []

    def fn(folder):
        calls.append(folder)
        (folder / "weights.bin").write_text("w")
        return {"checkpoint": str(folder / "weights.bin"), "nested": [{"dir": folder}], "other": "/elsewhere/x"}

    old = tmp_path / "a" / "stages"
    folder, result, reused = run_stage(old, "train", {"demos": str(old / "demos" / "d.hdf5"), "n": 1}, fn)
    assert not reused and result["checkpoint"] == str(folder / "weights.bin")
    new = tmp_path / "b" / "stages"
    shutil.copytree(old, new)
    shutil.rmtree(tmp_path / "a")
    moved, again, reused = run_stage(new, "train", {"demos": str(new / "demos" / "d.hdf5"), "n": 1}, fn)
    assert reused and len(calls) == 1 and moved.name == folder.name
    assert again["checkpoint"] == str(moved / "weights.bin") and Path(again["checkpoint"]).read_text() == "w"
    assert again["nested"] == [{"dir": str(moved)}] and again["other"] == "/elsewhere/x"
    assert str(tmp_path / "a") not in (moved / "stage.json").read_text()
    # a path outside the root is part of the identity as written
    _, _, reused = run_stage(new, "train", {"demos": str(tmp_path / "c" / "d.hdf5"), "n": 1}, fn)
    assert not reused and len(calls) == 2


def test_checkpoint_identity_is_its_content_not_its_place(tmp_path):
    import os
    import shutil

    import pytest

    from savla.errors import SavlaError
    from savla.experiments.pipeline import checkpoint_id

    ckpt = tmp_path / "final"
    (ckpt / "spatial").mkdir(parents=True)
    for name, text in (("model.safetensors", "weights"), ("config.json", "{}"), ("spatial/model.safetensors", "enc")):
        (ckpt / name).write_text(text)
    copy = tmp_path / "copy"
    shutil.copytree(ckpt, copy)
    os.utime(copy / "model.safetensors", ns=(1, 1))
    assert checkpoint_id(ckpt) == checkpoint_id(copy)
    (copy / "trainer.pt").write_text("optimizer state: not what the policy plays with")
    assert checkpoint_id(ckpt) == checkpoint_id(copy)
    (copy / "spatial" / "model.safetensors").write_text("another encoder")
    assert checkpoint_id(ckpt) != checkpoint_id(copy)
    with pytest.raises(SavlaError, match="not a policy checkpoint folder"):
        checkpoint_id(tmp_path)


def test_a_setting_added_at_its_old_behaviour_keeps_the_stages_cached_before_it(tmp_path):
    """config.added_setting: at its default the new field is left out of a stage's key, so a stage
    cached by code that did not have the field is found; any other value keys a new stage."""
    import dataclasses

    from savla import config as config_lib
    from savla.experiments.quickstart import QuickstartConfig, rl_config

    @dataclasses.dataclass
    class Inner:
        lr: float = 1e-3
        replay: int = config_lib.added_setting(0)

    @dataclasses.dataclass
    class Outer:
        steps: int = 10
        inner: Inner = dataclasses.field(default_factory=Inner)

    before = {"steps": 10, "inner": {"lr": 1e-3}}  # what the code wrote before `replay` existed
    assert config_lib.cache_dict(Outer()) == before
    assert config_lib.to_dict(Outer())["inner"]["replay"] == 0  # records (config.yaml, provenance) keep it
    assert config_lib.cache_dict(Outer(inner=Inner(replay=2)))["inner"]["replay"] == 2
    calls = []
    run_stage(tmp_path, "rl", {"cfg": before}, lambda d: calls.append(1) or {"n": len(calls)})
    _, _, reused = run_stage(tmp_path, "rl", {"cfg": config_lib.cache_dict(Outer())}, lambda d: calls.append(1) or {})
    _, _, reused_other = run_stage(tmp_path, "rl", {"cfg": config_lib.cache_dict(Outer(inner=Inner(replay=1)))},
                                   lambda d: calls.append(1) or {})
    assert reused and not reused_other and len(calls) == 2
    # the real one: ppo.replay_rollouts came after the quickstart's RL stages of 449eb9d were cached
    rl = config_lib.cache_dict(rl_config(QuickstartConfig()))
    assert "replay_rollouts" not in rl["ppo"] and "update_epochs" in rl["ppo"]


def _counting_stage(calls: list[Path]):
    def fn(folder: Path) -> dict[str, int]:
        calls.append(folder)
        (folder / "artefact.txt").write_text(str(len(calls)))
        return {"value": len(calls)}

    return fn


def test_a_stage_computed_by_other_code_is_computed_again_and_the_old_one_kept(tmp_path):
    import json

    calls: list[Path] = []
    fn = _counting_stage(calls)
    folder, first, _ = run_stage(tmp_path, "rl", {"a": 1}, fn, code="aaaaaaaaaaaa")
    assert json.loads((folder / "stage.json").read_text())["code"] == "aaaaaaaaaaaa"
    same, again, reused = run_stage(tmp_path, "rl", {"a": 1}, fn, code="aaaaaaaaaaaa")
    assert reused and again == first and len(calls) == 1
    new_folder, result, reused = run_stage(tmp_path, "rl", {"a": 1}, fn, code="bbbbbbbbbbbb")
    assert not reused and result == {"value": 2} and new_folder == folder  # the stage keeps its folder
    kept = folder.with_name(folder.name + "~aaaaaaaaaaaa")
    assert (kept / "artefact.txt").read_text() == "1" and (folder / "artefact.txt").read_text() == "2"
    assert json.loads((kept / "stage.json").read_text())["code"] == "aaaaaaaaaaaa"
    # the old code again: the stage in its folder is now the other code's, set aside in turn (a second name)
    _, result, reused = run_stage(tmp_path, "rl", {"a": 1}, fn, code="aaaaaaaaaaaa")
    assert not reused and result == {"value": 3}
    assert sorted(p.name for p in tmp_path.joinpath("rl").iterdir()) == sorted(
        [folder.name, folder.name + "~aaaaaaaaaaaa", folder.name + "~bbbbbbbbbbbb"])


def test_any_code_takes_a_stage_of_other_code_as_it_is(tmp_path, caplog):
    import logging

    calls: list[Path] = []
    fn = _counting_stage(calls)
    run_stage(tmp_path, "rl", {"a": 1}, fn, code="aaaaaaaaaaaa")
    with caplog.at_level(logging.WARNING):
        _, result, reused = run_stage(tmp_path, "rl", {"a": 1}, fn, reuse="any_code", code="bbbbbbbbbbbb")
    assert reused and result == {"value": 1} and len(calls) == 1
    assert "other code (aaaaaaaaaaaa" in caplog.text and "any_code" in caplog.text


def test_an_interrupted_stage_resumes_only_under_the_code_that_began_it(tmp_path):
    seen: list[list[str]] = []

    def interrupted(folder: Path) -> dict[str, int]:
        (folder / "partial.ckpt").write_text("half")
        raise RuntimeError("killed")

    def resume(folder: Path) -> dict[str, int]:
        seen.append(sorted(p.name for p in folder.iterdir()))
        return {"ok": 1}

    for code in ("aaaaaaaaaaaa", "aaaaaaaaaaaa"):
        try:
            run_stage(tmp_path, "rl", {"a": 1}, interrupted, code=code)
        except RuntimeError:
            pass
    run_stage(tmp_path, "rl", {"a": 1}, resume, code="aaaaaaaaaaaa")  # same code: its partial files are there to resume
    assert seen[-1] == ["partial.ckpt", "stage.started.json"]
    for p in tmp_path.joinpath("rl").iterdir():
        (p / "stage.json").unlink()
    run_stage(tmp_path, "rl", {"a": 1}, resume, code="bbbbbbbbbbbb")  # other code: starts from an empty folder
    assert seen[-1] == ["stage.started.json"]


def test_stages_recorded_before_the_code_was_are_of_unknown_code(tmp_path):
    """A finished stage without a code field, and a stage folder with files but no marker, count as
    other code: computed again under ``same_code``, taken under ``any_code``."""
    import json

    from savla.experiments.cache import UNKNOWN_CODE, recorded_code, stage_folder

    folder = stage_folder(tmp_path, "sft", {"a": 1})
    folder.mkdir(parents=True)
    (folder / "stage.json").write_text(json.dumps({"stage": "sft", "payload": {"a": 1}, "wall_s": 1.0, "result": {"value": 0}}))
    assert recorded_code(folder) == UNKNOWN_CODE
    _, result, reused = run_stage(tmp_path, "sft", {"a": 1}, lambda f: {"value": 9}, reuse="any_code", code="cccccccccccc")
    assert reused and result == {"value": 0}
    _, result, reused = run_stage(tmp_path, "sft", {"a": 1}, lambda f: {"value": 9}, code="cccccccccccc")
    assert not reused and result == {"value": 9} and folder.with_name(folder.name + "~unknown").is_dir()
    bare = stage_folder(tmp_path, "sft", {"a": 2})
    bare.mkdir(parents=True)
    assert recorded_code(bare) is None  # empty: nothing to keep
    (bare / "leftover.txt").write_text("x")
    assert recorded_code(bare) == UNKNOWN_CODE


def test_the_fingerprint_follows_every_module_and_nothing_else(tmp_path):
    from savla.utils.code_version import code_version, fingerprint

    pkg = tmp_path / "pkg"
    (pkg / "sub" / "__pycache__").mkdir(parents=True)
    (pkg / "a.py").write_text("x = 1\n")
    (pkg / "sub" / "b.py").write_text("y = 2\n")
    base = fingerprint(pkg)
    (pkg / "sub" / "__pycache__" / "b.cpython-311.pyc").write_bytes(b"\0")
    (pkg / "notes.md").write_text("not code")
    assert fingerprint(pkg) == base
    (pkg / "sub" / "b.py").write_text("y = 3\n")
    assert fingerprint(pkg) != base
    (pkg / "sub" / "b.py").write_text("y = 2\n")
    (pkg / "sub" / "b.py").rename(pkg / "b.py")  # the same bytes under another module path is other code
    assert fingerprint(pkg) != base
    assert len(code_version()) == 12 and code_version() == code_version()


def test_side_by_side_recomputes_a_stage_of_other_code(tmp_path):
    import json

    from savla.experiments.cache import StageCall, Stages, stage_folder

    folder = stage_folder(tmp_path, "eval", {"e": 1})
    run_stage(tmp_path, "eval", {"e": 1}, _echo_stage, code="aaaaaaaaaaaa")
    stages = Stages(tmp_path, code="bbbbbbbbbbbb")
    try:
        out = stages.side_by_side([StageCall("eval", "one", {"e": 1}, _echo_stage), StageCall("eval", "two", {"e": 2}, _echo_stage)], workers=2)
    finally:
        stages.close()
    assert [r for _, r in out] == [{"folder": folder.name}, {"folder": stage_folder(tmp_path, "eval", {"e": 2}).name}]
    assert stages.ran == {"one", "two"}
    assert json.loads((folder / "stage.json").read_text())["code"] == "bbbbbbbbbbbb"  # the parent's code, recorded by the child
    assert (folder.with_name(folder.name + "~aaaaaaaaaaaa") / "stage.json").is_file()


def _echo_stage(folder: Path) -> dict[str, str]:
    return {"folder": folder.name}


def test_the_data_caches_follow_the_code_that_fills_them(monkeypatch, tmp_path):
    """The spatial renders' cache file and the SFT feature cache's key change with the fingerprint of the
    code that produces them (an env or encoder edit is not trained on stale renders or features)."""
    import savla.data.demo_batches as demo_batches
    import savla.train.spatial as spatial
    from savla.train.spatial import SpatialDataConfig, cache_path
    from savla.utils.code_version import code_version

    cfg = SpatialDataConfig(cache_dir=str(tmp_path))
    before = cache_path(cfg, "train")
    assert cache_path(cfg, "train") == before
    monkeypatch.setattr(spatial, "code_version", lambda *parts: "edited" + "/".join(parts))
    assert cache_path(cfg, "train") != before
    assert code_version(*spatial.RENDER_CODE) != code_version(*demo_batches.FEATURE_CODE)  # each its own scope


def test_stages_lists_each_stage_and_its_code_and_prunes_only_set_aside_ones(tmp_path, capsys):
    import json

    from savla.cli.main import main
    from savla.experiments.cache import list_stages
    from savla.utils.code_version import code_version

    root = tmp_path / "run" / "stages"
    here = code_version()
    run_stage(root, "rl", {"a": 1}, lambda f: {"v": 1}, code="aaaaaaaaaaaa")
    run_stage(root, "rl", {"a": 1}, lambda f: {"v": 2})  # this code: the first one is set aside
    run_stage(root, "eval", {"e": 1}, lambda f: {"v": 3}, code="bbbbbbbbbbbb")  # other code, kept in its place

    def unfinished(folder):
        raise RuntimeError("killed")

    try:
        run_stage(root, "eval", {"e": 2}, unfinished)
    except RuntimeError:
        pass
    (root / "rl" / "notes~mine").mkdir()  # a folder that holds no stage record is neither listed nor pruned
    states = {(s.stage, s.state, s.code) for s in list_stages(root)}
    assert states == {("rl", "finished", here), ("rl", "set aside", "aaaaaaaaaaaa"),
                      ("eval", "finished", "bbbbbbbbbbbb"), ("eval", "unfinished", here)}

    assert main(["stages", str(tmp_path / "run")]) == 0  # a quickstart folder: its stages/ is the root
    listed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert (listed["stages"], listed["finished_this_code"], listed["finished_other_code"], listed["unfinished"], listed["set_aside"]) == (4, 1, 1, 1, 1)
    assert main(["stages", str(root), "--prune"]) == 0
    pruned = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert (pruned["pruned"], pruned["set_aside"], pruned["stages"]) == (1, 0, 4)
    assert {(s.stage, s.state) for s in list_stages(root)} == {("rl", "finished"), ("eval", "finished"), ("eval", "unfinished")}
    assert (root / "rl" / "notes~mine").is_dir()

    assert main(["stages", str(tmp_path / "nowhere")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a folder of cached stages" in err[0]


def test_reuse_is_a_checked_setting_of_the_quickstart_and_of_experiments():
    import pytest

    from savla.experiments.config import ArmConfig, ExperimentConfig
    from savla.experiments.quickstart import QuickstartConfig

    assert QuickstartConfig().reuse == "same_code" and QuickstartConfig(reuse="any_code").reuse == "any_code"
    arms = [ArmConfig(name="a", policy="plain")]
    assert ExperimentConfig(arms=arms).reuse == "same_code"
    for make in (lambda: QuickstartConfig(reuse="sometimes"), lambda: ExperimentConfig(arms=arms, reuse="sometimes")):
        with pytest.raises(ValueError, match="reuse must be one of"):
            make()
