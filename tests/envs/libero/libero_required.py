"""LIBERO tests need the optional LIBERO packages: skip without them, fail when CI requires them.

CI sets ``SAVLA_REQUIRE_LIBERO=1`` after ``bash scripts/install_libero.sh``; then a missing
package is a failure with the install hint, not a silent skip.
"""

from __future__ import annotations

import os

import pytest

from savla.errors import SavlaError


def require_libero(plus: bool = True) -> None:
    """Call at module level: skip (or fail under ``SAVLA_REQUIRE_LIBERO=1``) unless LIBERO is ready."""
    from savla.envs.libero import setup_libero

    try:
        setup_libero(plus=plus)
        return
    except SavlaError as exc:
        missing = str(exc)
    if os.environ.get("SAVLA_REQUIRE_LIBERO") == "1":
        pytest.fail(f"SAVLA_REQUIRE_LIBERO=1 but {missing}", pytrace=False)
    pytest.skip(f"LIBERO not installed: {missing}", allow_module_level=True)
