"""A map of what a partial-view agent has seen, so a whole-grid model can act on minigrid's raw 7x7 view.

Upstream minigrid gives ``gymnasium.make("BabyAI-GoToLocal-v0")``'s agent its own egocentric view
(``env.gen_obs()['image']``: the 7x7 cells in front of it, the agent at view cell ``(3, 6)`` facing up),
its compass (``direction``) and the mission, never its position. :class:`ViewMap` keeps, per episode,
every cell the agent has seen, in the room's own coordinates, from those alone:

* **where a view lies**: view cell ``(i, j)`` is ``6 - j`` cells ahead of the agent and ``i - 3`` to its
  right, the compass giving ahead;
* **where the agent is** (dead reckoning): after each action, the pose the dynamics model (the method's
  own: learned by default) predicts over the map, or the pose it had, whichever the new view agrees with
  on more of the cells already seen (a move the model gets wrong costs nothing);
* **where the room is**: the levels such a model was trained on are one room of the model's grid size,
  walled around (``goto``, ``goto-distractor``), so the seen walls place the map in the grid; in an 8x8
  room the first view always does (no other placement fits the walls it shows). Until one placement
  fits, the agent turns.

The grid the model gets is that room: the seen cells, the agent in its cell, and every cell not seen yet
empty floor. While the mission's object has not been seen, the agent turns in place (a scripted search,
not learned: it is the one part of acting on raw views that no model here learned); once it is seen, the
model acts on the map as on a full grid. Knowledge: learned (the map's dynamics) plus this scripted search.
"""

from __future__ import annotations

import numpy as np

from ucap.core.embodiments import DIR_VECTORS, Embodiment, primitive
from ucap.core.errors import UcapError
from ucap.core.grid import AGENT, WALL
from ucap.core.observations import VIEW
from ucap.world.frames import pose_of

UNSEEN, EMPTY = 0, 1
_AHEAD, _MIDDLE = VIEW - 1, VIEW // 2  # the agent's view cell is (_MIDDLE, _AHEAD)


class ViewMap:
    """One episode's map of a ``grid`` (width, height) room from the agent's views; ``dynamics`` answers
    where an action takes it (``successor(frame, action)``)."""

    def __init__(self, grid: tuple[int, int], embodiment: Embodiment, dynamics):
        if dynamics is None:
            raise UcapError("acting on a partial view keeps a map of what the agent saw, which needs a dynamics "
                            "model (a planner's, or --dynamics-model)")
        self.grid, self.embodiment, self.dynamics = tuple(grid), embodiment, dynamics
        turns = [a for a in ("left", "right", "turn_around") if primitive(a).id in embodiment.actions]
        self.turn = primitive(turns[0]).id if turns else None
        self.reset()

    def reset(self) -> None:
        self.cells: dict[tuple[int, int], tuple[int, int, int]] = {}
        self.position = (0, 0)  # relative to the episode's start until the room is placed, then the room's
        self.offset: tuple[int, int] | None = None
        self.last: tuple[int, int] | None = None  # the action of the last step and the direction it left

    def _cells_of(self, view: np.ndarray, direction: int, position) -> dict:
        """The seen cells of ``view`` at ``position`` facing ``direction``."""
        fx, fy = DIR_VECTORS[direction]
        rx, ry = -fy, fx
        out = {}
        for i, j in np.argwhere(view[..., 0] != UNSEEN):
            if (i, j) == (_MIDDLE, _AHEAD):
                continue  # the agent's own cell shows what it carries
            ahead, right = _AHEAD - j, i - _MIDDLE
            out[(position[0] + fx * ahead + rx * right, position[1] + fy * ahead + ry * right)] = tuple(
                int(v) for v in view[i, j])
        return out

    def _agreement(self, view, direction, position) -> int:
        seen = self._cells_of(view, direction, position)
        return sum(self.cells.get(cell) == code for cell, code in seen.items()) - sum(
            cell in self.cells and self.cells[cell] != code for cell, code in seen.items())

    def observe(self, obs: dict) -> np.ndarray | None:
        """Take the env's raw observation; the room as a full grid with the agent in it (None: the room is
        not placed yet)."""
        view, direction = obs["image"], int(obs["direction"])
        if self.last is not None and self.offset is not None:
            action, before = self.last
            frame = self._frame(before)
            nxt = self.dynamics.successor(frame, action)
            if nxt is not None:
                x, y, _ = pose_of(nxt)
                moved = (x - self.offset[0], y - self.offset[1])
                if moved != self.position and self._agreement(view, direction, moved) >= self._agreement(
                        view, direction, self.position):
                    self.position = moved
        self.cells.update(self._cells_of(view, direction, self.position))
        self.cells[self.position] = (EMPTY, 0, 0)
        fits = self._placements() if self.offset is None else [self.offset] * self._fits(self.offset)
        if not fits:
            raise UcapError(f"the agent's views do not fit the {self.grid[0]}x{self.grid[1]} room walled around, the "
                            "grid the model was trained on: this level is another size or has inner walls (give "
                            "the full grid, minigrid's FullyObsWrapper, to see what the model can take)")
        self.offset = fits[0] if len(fits) == 1 else None
        return None if self.offset is None else self._frame(direction)

    def acted(self, action: int, direction: int) -> None:
        self.last = (int(action), int(direction))

    def _fits(self, offset) -> bool:
        """Whether shifting the map by ``offset`` puts the agent inside the room and every seen wall, and only
        walls, on its border."""
        (ox, oy), (width, height) = offset, self.grid
        if not (1 <= self.position[0] + ox <= width - 2 and 1 <= self.position[1] + oy <= height - 2):
            return False
        return all(0 <= x + ox < width and 0 <= y + oy < height
                   and (code[0] == WALL) == (x + ox in (0, width - 1) or y + oy in (0, height - 1))
                   for (x, y), code in self.cells.items())

    def _placements(self) -> list[tuple[int, int]]:
        width, height = self.grid
        return [(ox, oy) for ox in range(-width, width + 1) for oy in range(-height, height + 1)
                if self._fits((ox, oy))]

    def _frame(self, direction: int) -> np.ndarray:
        width, height = self.grid
        frame = np.zeros((width, height, 3), dtype=np.uint8)
        frame[..., 0] = EMPTY
        frame[[0, -1], :, 0] = WALL
        frame[:, [0, -1], 0] = WALL
        ox, oy = self.offset
        for (x, y), code in self.cells.items():
            frame[x + ox, y + oy] = code
        frame[self.position[0] + ox, self.position[1] + oy] = (AGENT, 0, direction)
        return frame
