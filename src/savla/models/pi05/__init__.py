"""The pi0.5 backbone (LeRobot's ``PI05Policy``) behind savla's policy interface.

Needs lerobot (``bash scripts/install_pi05.sh`` or ``make pi05`` builds ``.venv-pi05``); only
:mod:`savla.models.pi05.config` imports without it. Checkpoints of either policy kind are saved
and loaded by :mod:`savla.models.checkpoint`::

    from savla.models.pi05 import Pi05Config, Pi05FlowPolicy
    policy = Pi05FlowPolicy(Pi05Config())                     # tiny, random: tests and device checks
    policy = Pi05FlowPolicy(Pi05Config(variant="pi05", weights="weights/pi05_base",
                                       tokenizer="weights/paligemma_tokenizer", image_size=224))
"""

from savla.models.pi05.config import Pi05Config, TinySizes

__all__ = ["Pi05Config", "Pi05FlowPolicy", "Pi05Prefix", "TinySizes"]


def __getattr__(name: str):  # the lerobot-backed parts load on first use, so the config imports anywhere
    if name in ("Pi05FlowPolicy", "Pi05Prefix"):
        from savla.models.pi05 import policy

        return getattr(policy, name)
    raise AttributeError(name)
