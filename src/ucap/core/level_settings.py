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
        # one plan, snapped to its end pose: 4 candidates chosen by the grounding (the 8x8 default) scored 0.786
        # against 0.797 on the maze's validation layouts, at 2.4x the time (docs/experiments/winback.md)
        "inference": {"nfe": 20, "candidates": 1, "snap": "reach"},
        "quick": {"warm_start": "goto-distractor", "episodes": 128, "curve_episodes": 32,
                  "figure1_agents": ("standard",),
                  # 4 noise draws a window: 9,500 steps cost what 6,000 of one draw did (31 CPU-minutes), and
                  # score 0.889 against 0.872 on validation layouts (docs/performance.md#noise-draws-in-the-maze);
                  # the step-counted settings are the 6,000-step run's scaled to 9,500 steps, as that run's.
                  "planner": {"route": "input", "window": 9, "noise_draws": 4, "steps": 9500, "warmup": 158,
                              "val_every": 1583, "ckpt_every": 1583, "snapshot_steps": (1583, 3167, 6333, 9500)},
                  "il": {"steps": 8000, "snapshot_steps": (1000, 2000, 4000, 8000)}},
    },
}


def level_settings(level: str, scope: str) -> dict:
    """What :data:`LEVEL_SETTINGS` changes on the level named ``level`` for ``scope`` (``inference`` or a run
    scale)."""
    return LEVEL_SETTINGS.get(level, {}).get(scope, {})
