"""ucap: universal cross-agent policies on BabyAI GoTo levels (Farama minigrid).

Importing ucap registers its gymnasium environments under the ``ucap/``
namespace (``gymnasium.make("ucap/GoToDistractor-v0", agent="dir8")``).
``ucap.load_agent`` (:mod:`ucap.act.agent`) is imported on first use, so
``import ucap`` does not import torch.
"""

from ucap.core import __version__  # noqa: F401
from ucap.core.embodiments import (  # noqa: E402
    Embodiment,
    all_embodiments,
    get_embodiment,
    load_embodiments,
    register_embodiment,
)
from ucap.core.errors import UcapError  # noqa: E402
from ucap.world.envs import LEVELS, get_level, make_env  # noqa: E402

__all__ = [
    "Embodiment",
    "LEVELS",
    "UcapError",
    "all_embodiments",
    "get_embodiment",
    "get_level",
    "load_agent",
    "load_embodiments",
    "make_env",
    "register_embodiment",
]


def __getattr__(name: str):
    if name == "load_agent":  # lazily: it needs torch
        from ucap.act.agent import load_agent

        return load_agent
    raise AttributeError(f"module 'ucap' has no attribute {name!r}")
