"""Session-wide: every cache the code writes by default goes to a temporary folder, not ``./runs``."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from savla.utils.cache_dir import CACHE_ENV


@pytest.fixture(scope="session", autouse=True)
def _isolated_cache_dir(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """``SAVLA_CACHE_DIR`` for this process and the subprocesses tests start (CLI smoke runs)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(CACHE_ENV, str(tmp_path_factory.mktemp("savla_cache")))
        yield
