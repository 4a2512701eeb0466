"""The main job end to end on a seconds-scale config; the second run reuses every stage."""

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _run(out):
    cmd = [sys.executable, "-m", "savla.cli.main", "quickstart", "--config", str(ROOT / "configs/quickstart/smoke.yaml"),
           f"out_dir={out}", f"spatial_preset={ROOT / 'configs/spatial/quick.yaml'}",
           f"sft_preset={ROOT / 'configs/sft/quick.yaml'}", f"rl_preset={ROOT / 'configs/rl/scan_dense.yaml'}"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1]), proc.stderr


def test_quickstart_runs_every_stage_then_reuses_them(tmp_path):
    out = tmp_path / "qs"
    first, _ = _run(out)
    assert set(first) >= {"wall_s", "report", "success_before", "success_after"}
    report = Path(first["report"]).read_text()
    assert "SA-VLA RL" in report and "| View |" in report
    assert (out / "rl_curve.png").is_file()
    assert list(out.glob("stages/eval_after/*/videos/*.mp4"))
    timings = json.loads((out / "summary.json").read_text())["timings"]
    assert set(timings) == {"demos", "spatial", "sft", "rl", "eval_before", "eval_after"} and timings["sft"] > 0
    second, log = _run(out)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["timings"] == timings  # the wall times each stage was computed in, not its lookup
    assert sorted(summary["reused"]) == sorted(timings)
    assert f"| sft | {timings['sft']} (reused) |" in Path(second["report"]).read_text()
    assert second["success_before"] == first["success_before"]
    assert second["success_after"] == first["success_after"]
    for stage in ("demos", "spatial", "sft", "rl", "eval_before", "eval_after"):
        assert f"[{stage}] reused" in log
