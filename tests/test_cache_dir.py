"""Caches go under SAVLA_CACHE_DIR when it is set, and the test session sets it to a temp folder."""

from __future__ import annotations

from pathlib import Path

import pytest

from savla.utils.cache_dir import CACHE_ENV, cache_location

ROOT = Path(__file__).resolve().parents[1]


def test_location_follows_the_variable(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.delenv(CACHE_ENV, raising=False)
    assert cache_location("spatial", "runs/spatial/cache") == "runs/spatial/cache"
    monkeypatch.setenv(CACHE_ENV, str(tmp_path))
    assert cache_location("spatial", "runs/spatial/cache") == str(tmp_path / "spatial")


def test_default_configs_cache_outside_the_working_copy_during_tests() -> None:
    from savla.train.sft import SFTConfig
    from savla.train.spatial import SpatialDataConfig

    for folder in (SFTConfig().feature_cache_dir, SpatialDataConfig().cache_dir):
        path = Path(str(folder)).resolve()
        assert not path.is_relative_to(ROOT), path


def test_make_clean_removes_every_default_cache_and_no_run_folder(monkeypatch: pytest.MonkeyPatch) -> None:
    import shutil
    import subprocess

    from savla.experiments.quickstart import QuickstartConfig
    from savla.train.sft import SFTConfig
    from savla.train.spatial import SpatialDataConfig

    if shutil.which("make") is None:
        pytest.fail("`make` is needed to read the clean target")
    dry = subprocess.run(["make", "-n", "clean"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    (line,) = [ln for ln in dry.splitlines() if ln.startswith("rm ")]
    removed = [Path(p) for p in line.split()[2:]]
    monkeypatch.delenv(CACHE_ENV, raising=False)
    for folder in (SFTConfig().feature_cache_dir, SpatialDataConfig().cache_dir, QuickstartConfig().out_dir):
        assert any(Path(str(folder)).is_relative_to(r) for r in removed), (folder, removed)
    assert Path("runs") not in removed and not any(Path("runs/sft").is_relative_to(r) for r in removed)
