"""Hand-drawn layouts: any embodiment on a grid you write as text.

Used by the tests to check every primitive action on walls, objects and
doors, and by users to probe an embodiment on a situation of their choosing::

    env = LayoutEnv('''
        WWWWW
        W.>.W
        W.A.W
        WWWWW''', agent="diagonal", targets=[(2, 2)])

Legend: ``W`` wall, ``.`` empty, ``D`` closed door, ``O`` open door,
``L`` locked door, ``K`` key, ``A`` ball, ``B`` box, and the agent as
``>`` (east), ``v`` (south), ``<`` (west), ``^`` (north). Objects are red,
doors yellow. ``targets`` are cells whose facing counts as success.
"""

from __future__ import annotations

import textwrap

from minigrid.core.grid import Grid
from minigrid.core.mission import MissionSpace
from minigrid.core.world_object import Ball, Box, Door, Key, Wall
from minigrid.minigrid_env import MiniGridEnv

from ucap.core.errors import UcapError
from ucap.world.envs.embodied import EmbodiedMixin

AGENT_CHARS = {">": 0, "v": 1, "<": 2, "^": 3}
CELL_FACTORIES = {
    ".": lambda: None,
    "W": Wall,
    "D": lambda: Door("yellow", is_open=False),
    "O": lambda: Door("yellow", is_open=True),
    "L": lambda: Door("yellow", is_open=False, is_locked=True),
    "K": lambda: Key("red"),
    "A": lambda: Ball("red"),
    "B": lambda: Box("red"),
}


def parse_layout(text: str) -> list[str]:
    rows = [r for r in textwrap.dedent(text).strip("\n").splitlines() if r.strip()]
    rows = [r.strip() for r in rows]
    if not rows or len({len(r) for r in rows}) != 1:
        raise UcapError("a layout needs equal-length, non-empty rows")
    agents = [c for r in rows for c in r if c in AGENT_CHARS]
    if len(agents) != 1:
        raise UcapError(f"a layout needs exactly one agent (one of {''.join(AGENT_CHARS)}), found {len(agents)}")
    unknown = {c for r in rows for c in r} - set(CELL_FACTORIES) - set(AGENT_CHARS)
    if unknown:
        raise UcapError(f"unknown layout characters {sorted(unknown)}")
    return rows


class LayoutEnv(EmbodiedMixin, MiniGridEnv):
    """A fixed hand-drawn layout; success when facing one of ``targets``."""

    def __init__(self, layout: str, agent="standard", targets=(), max_steps: int = 100, **kwargs):
        self.rows = parse_layout(layout)
        self.targets = [tuple(t) for t in targets]
        super().__init__(mission_space=MissionSpace(mission_func=lambda: "reach a target"),
                         width=len(self.rows[0]), height=len(self.rows), max_steps=max_steps,
                         see_through_walls=True, **kwargs)
        self._setup_embodiment(agent)

    def _gen_grid(self, width, height):
        self.grid = Grid(width, height)
        for y, row in enumerate(self.rows):
            for x, char in enumerate(row):
                if char in AGENT_CHARS:
                    self.agent_pos, self.agent_dir = (x, y), AGENT_CHARS[char]
                else:
                    obj = CELL_FACTORIES[char]()
                    if obj is not None:
                        self.grid.set(x, y, obj)
        self.mission = "reach a target"

    @property
    def target_cells(self) -> list[tuple[int, int]]:
        return list(self.targets)

    def _task_status(self, action: int) -> tuple[float, bool]:
        if tuple(int(v) for v in self.front_pos) in self.targets:
            return self._reward(), True
        return 0.0, False
