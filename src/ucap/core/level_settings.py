"""Per-level settings: what was measured best on one level where it differs from the 8x8 levels', in one table.

Apart from the level definitions (:mod:`ucap.world.envs.levels`) so that a change of a pipeline's scale on one
level does not change what a dataset is (a data stage's cache key follows the code it runs).
"""

from __future__ import annotations

#: Every setting measured best on one level where it differs from the 8x8 levels' (each chosen on that level's
#: validation layouts; the measurements: docs/experiments/maze.md), in one table: ``inference`` changes what the
#: ``efficient`` inference preset does there (every command), a run scale's name (``quick``) what that scale's
#: pipeline does there (:attr:`ucap.experiments.presets.ReproducePreset.levels`). Keys are level names
#: (:func:`ucap.world.envs.levels.get_level`'s ``.name``).
LEVEL_SETTINGS: dict[str, dict[str, dict]] = {
    "goto-distractor-large": {
        "inference": {"nfe": 20},
        "quick": {"warm_start": "goto-distractor", "episodes": 128, "curve_episodes": 32,
                  "figure1_agents": ("standard",),
                  "planner": {"route": "input", "window": 9, "steps": 6000,
                              "snapshot_steps": (1000, 2000, 4000, 6000)},
                  "il": {"steps": 8000, "snapshot_steps": (1000, 2000, 4000, 8000)}},
    },
}


def level_settings(level: str, scope: str) -> dict:
    """What :data:`LEVEL_SETTINGS` changes on the level named ``level`` for ``scope`` (``inference`` or a run
    scale)."""
    return LEVEL_SETTINGS.get(level, {}).get(scope, {})
