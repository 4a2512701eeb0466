"""Thread settings: the CLI makes idle OpenMP threads wait passively unless the user chose a policy."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from savla.utils.threads import passive_openmp_waits

PROBE = """
import os, sys
import savla.cli.main as cli
assert "torch" not in sys.modules  # importing the CLI leaves torch (and libgomp) unloaded
cli.main(["envs", "list"])
print(os.environ.get("OMP_WAIT_POLICY"))
"""


def test_passive_unless_the_user_chose(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("OMP_WAIT_POLICY", raising=False)
    monkeypatch.delenv("GOMP_SPINCOUNT", raising=False)
    passive_openmp_waits()
    assert os.environ["OMP_WAIT_POLICY"] == "PASSIVE"
    monkeypatch.setenv("OMP_WAIT_POLICY", "ACTIVE")
    passive_openmp_waits()
    assert os.environ["OMP_WAIT_POLICY"] == "ACTIVE"
    monkeypatch.delenv("OMP_WAIT_POLICY")
    monkeypatch.setenv("GOMP_SPINCOUNT", "1000")
    passive_openmp_waits()
    assert "OMP_WAIT_POLICY" not in os.environ


def test_cli_sets_it_before_torch_is_imported() -> None:
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")}
    r = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip().splitlines()[-1] == "PASSIVE"
