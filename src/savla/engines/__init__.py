"""Where work runs: locally or on a Ray cluster. Shared by RL (:mod:`savla.rl.engines`) and
evaluation (:mod:`savla.eval.ray_eval`).

``config``: the ``engine.*`` keys (no Ray import); ``cluster``: joining or starting the cluster;
``transfer``: shipping a policy to actors as config + numpy weights; ``netns``: running Ray inside a
loopback-only network namespace. Importing savla never imports Ray; only ``engine.kind=ray`` does.
"""

from __future__ import annotations

from savla.errors import SavlaError


def require_ray() -> None:
    """Fail with the install hint when ``engine.kind=ray`` is asked for without Ray."""
    try:
        import ray  # noqa: F401
    except ImportError:
        raise SavlaError("engine.kind=ray needs Ray: pip install 'savla[ray]'") from None
