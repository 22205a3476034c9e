"""ucap: universal cross-agent policies on BabyAI GoTo levels (Farama minigrid).

Importing ucap registers its gymnasium environments under the ``ucap/``
namespace (``gymnasium.make("ucap/GoToDistractor-v0", agent="dir8")``).
``ucap.load_agent`` (:mod:`ucap.agent`) is imported on first use, so
``import ucap`` does not import torch.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("ucap")
except PackageNotFoundError:  # running from a source tree without install
    __version__ = "0.0.0+unknown"

from ucap.embodiments import (  # noqa: E402
    Embodiment,
    all_embodiments,
    get_embodiment,
    load_embodiments,
    register_embodiment,
)
from ucap.envs import LEVELS, get_level, make_env  # noqa: E402
from ucap.errors import UcapError  # noqa: E402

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
        from ucap.agent import load_agent

        return load_agent
    raise AttributeError(f"module 'ucap' has no attribute {name!r}")
