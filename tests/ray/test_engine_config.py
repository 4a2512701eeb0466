"""The engine switch without starting Ray: config validation, lazy import, work split, CLI errors."""

from __future__ import annotations

import itertools
import subprocess
import sys
from pathlib import Path

import pytest

from savla import config as config_lib
from savla.errors import SavlaError
from savla.rl.config import RLConfig
from savla.rl.engines import EngineConfig

ROOT = Path(__file__).resolve().parents[2]


def test_engine_keys_resolve_from_overrides() -> None:
    cfg = config_lib.resolve(RLConfig, ROOT / "configs" / "rl" / "smoke.yaml",
                             ["engine.kind=ray", "engine.address=auto", "engine.num_env_workers=4", "engine.placement=disaggregated"])
    assert cfg.engine == EngineConfig(kind="ray", address="auto", num_env_workers=4, placement="disaggregated")
    assert RLConfig().engine.kind == "local"  # the default changes nothing for existing runs


@pytest.mark.parametrize("override", ["engine.kind=spark", "engine.placement=remote", "engine.num_env_workers=0",
                                      "engine.max_restarts=-1", "engine.num_cpus=0"])
def test_bad_engine_values_are_config_errors(override: str) -> None:
    with pytest.raises(SavlaError, match="engine"):
        config_lib.resolve(RLConfig, None, [override])


def test_savla_never_imports_ray_on_the_local_engine() -> None:
    code = ("import sys; import savla.rl.trainer, savla.eval.runner, savla.cli.main; "
            "from savla.eval.ray_eval import episodes_runner; from savla.rl.engines import EngineConfig; "
            "episodes_runner(EngineConfig(), None); print('ray' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600, check=True)
    assert r.stdout.strip() == "False"


def test_split_deals_contiguous_near_equal_shares() -> None:
    pytest.importorskip("ray")
    from savla.rl.engines.ray_engine import split

    assert split(5, 2) == [(0, 3), (3, 5)]
    assert split(4, 4) == [(0, 1), (1, 2), (2, 3), (3, 4)]
    shares = split(64, 6)
    assert shares[0][0] == 0 and shares[-1][1] == 64 and all(a[1] == b[0] for a, b in itertools.pairwise(shares))
    assert {hi - lo for lo, hi in shares} == {10, 11}


def test_every_actor_kind_of_a_run_counts_toward_the_cluster_check(monkeypatch: pytest.MonkeyPatch) -> None:
    """Learners, the rollout actor and env workers live at once: a 2-CPU cluster cannot hold one of each
    (checked one kind at a time, that run used to wait for ever)."""
    pytest.importorskip("ray")
    from savla.rl.engines import cluster

    e = EngineConfig(kind="ray", placement="disaggregated", num_env_workers=1, num_learners=1)
    assert e.ray_cpus() == {"env workers": 1.0, "rollout actor": 1.0, "learner actors": 1.0}
    assert EngineConfig(kind="ray", num_env_workers=3).ray_cpus() == {"env workers": 3.0}  # colocated, no learners
    monkeypatch.setattr(cluster.ray, "cluster_resources", lambda: {"CPU": 2.0})
    monkeypatch.setattr(cluster._Session, "started", True)  # a private cluster: it will never grow
    with pytest.raises(SavlaError, match=r"ask for 3 Ray CPUs \(env workers 1, rollout actor 1, learner actors 1\) but the cluster has 2"):
        cluster.check_cpus(e)
    cluster.check_cpus(EngineConfig(kind="ray", placement="disaggregated", num_env_workers=1))  # 2 fit 2
