"""ucap's environments: embodied minigrid levels, registered with gymnasium.

``import ucap`` registers ``ucap/GoTo-v0``, ``ucap/GoToDistractor-v0`` and
``ucap/GoToDistractorLarge-v0``; each takes ``agent=`` (name or id).
"""

import gymnasium

from ucap.world.envs.embodied import EmbodiedMixin
from ucap.world.envs.layout import LayoutEnv
from ucap.world.envs.levels import (
    INSTRUCTIONS,
    LEVELS,
    GoToMazeLevel,
    GoToObjectLevel,
    LevelSpec,
    get_level,
    make_env,
    parse_levels,
)


def register_envs() -> None:
    """Register every level with gymnasium (idempotent)."""
    for spec in LEVELS.values():
        if spec.gym_id not in gymnasium.registry:
            gymnasium.register(
                id=spec.gym_id,
                entry_point=f"{spec.entry_point.__module__}:{spec.entry_point.__name__}",
                kwargs=dict(spec.kwargs),
            )


register_envs()

__all__ = [
    "INSTRUCTIONS", "LEVELS", "EmbodiedMixin", "GoToMazeLevel", "GoToObjectLevel",
    "LayoutEnv", "LevelSpec", "get_level", "make_env", "parse_levels", "register_envs",
]
