"""Training and evaluation give the numbers recorded in golden.json, exactly (timings aside).

A refactor that moves code must not move a single logged number; see golden_runs.py for the runs
and for how (and when) to re-record. Each machine kind it was recorded on replays its own record
exactly; another kind is compared with the first record within float rounding.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import pytest

sys.path.insert(0, str(Path(__file__).parent))

from golden_runs import machine, record, records  # noqa: E402

RUNS = ("demos", "sft", "rl", "eval_ode", "eval_policy", "expert", "phases")


RECORDS = records()
OWN = [r for r in RECORDS if r["machine"] == machine()]
SAME_MACHINE = bool(OWN)
RECORDED = OWN[0] if OWN else RECORDS[0]


def _close(got: Any, want: Any, where: str = "") -> list[str]:
    """Where ``got`` departs from ``want`` on another machine: structure, keys, flags and counts exact;
    floats within 1e-3 relative (other CPU kernels round differently); content hashes of rendered
    images or float arrays not compared (one rounding changes them)."""
    if isinstance(want, dict):
        if not isinstance(got, dict) or set(got) != set(want):
            return [f"{where}: keys {sorted(got) if isinstance(got, dict) else got!r} != {sorted(want)}"]
        return [d for k in want for d in _close(got[k], want[k], f"{where}.{k}")]
    if isinstance(want, list):
        if not isinstance(got, list) or len(got) != len(want):
            return [f"{where}: {got!r} != {want!r}"]
        return [d for i, (g, w) in enumerate(zip(got, want)) for d in _close(g, w, f"{where}[{i}]")]
    if isinstance(want, float) and isinstance(got, (int, float)) and not isinstance(got, bool):
        return [] if got == pytest.approx(want, rel=1e-3, abs=1e-6) else [f"{where}: {got} != {want}"]
    if isinstance(want, str) and isinstance(got, str) and len(want) == 16 and all(c in "0123456789abcdef" for c in want):
        return []  # a content hash
    return [] if got == want else [f"{where}: {got!r} != {want!r}"]


@pytest.fixture(scope="module")
def golden() -> dict[str, Any]:
    return RECORDED["runs"]


@pytest.fixture(scope="module")
def replayed(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    return json.loads(json.dumps(record(tmp_path_factory.mktemp("golden"))))  # through JSON, as recorded


@pytest.mark.slow
@pytest.mark.parametrize("run", RUNS)
def test_run_replays_its_recorded_numbers(run: str, golden: dict[str, Any], replayed: dict[str, Any]) -> None:
    """Exactly on the machine kind golden.json was recorded on (torch build, CPU kernels); elsewhere
    within float rounding (``_close``). Re-record with ``golden_runs.py --write`` from unchanged code."""
    if SAME_MACHINE:
        assert replayed[run] == golden[run]
    else:
        assert not _close(replayed[run], golden[run]), _close(replayed[run], golden[run])[:10]


def test_the_cross_machine_comparison_can_fail(golden: dict[str, Any]) -> None:
    moved = json.loads(json.dumps(golden["rl"]))
    moved["metrics"][1]["train/pg_loss"] = moved["metrics"][1]["train/pg_loss"] * 1.01 + 1e-3
    assert _close(moved, golden["rl"]) and not _close(golden["rl"], golden["rl"])
    flipped = json.loads(json.dumps(golden["eval_ode"]))
    flipped["episodes"]["0"][0]["success"] = not flipped["episodes"]["0"][0]["success"]
    assert _close(flipped, golden["eval_ode"])


@pytest.mark.parametrize("index", range(len(RECORDS)))
def test_golden_holds_every_run_with_numbers(index: int) -> None:
    runs = RECORDS[index]["runs"]
    assert set(runs) == set(RUNS)
    assert len(runs["rl"]["metrics"]) == 3 and runs["rl"]["metrics"][1]["train/grad_norm_policy"] > 0
    assert any("eval/success_rate" in m for m in runs["sft"]["metrics"])
    assert runs["eval_ode"]["summary"]["episodes"] == 2 and runs["eval_policy"]["summary"]["noise"]["mode"] != "ode"


def test_one_record_per_machine_kind() -> None:
    kinds = [json.dumps(r["machine"], sort_keys=True) for r in RECORDS]
    assert len(kinds) == len(set(kinds))
