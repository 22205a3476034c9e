"""The embodiment-aware step: 19 primitive actions on any minigrid environment.

:class:`EmbodiedMixin` goes before a ``MiniGridEnv`` subclass in the bases.
It replaces minigrid's 7-action ``step`` with the 19 primitives of
:mod:`ucap.core.embodiments` (the authors' code) and the partial view with
the full symbolic grid:

* the action space is always ``Discrete(19)``; an action outside the agent's
  embodiment is a no-op that still counts a step (``info["legal"]`` says so);
  ``info["action_mask"]`` of ``reset`` and every ``step`` is the agent's legal
  actions as int8 over the 19 primitives (Gymnasium's masking convention);
* a move checks only its destination cell: it happens when the cell is empty
  or ``can_overlap()`` (an open door), so diagonal moves can cut corners
  between two walls, as in the reference;
* wsad moves (9-12) turn the agent even when the move is blocked;
* ``truncated`` is a boolean and the reward is in ``reward`` (the reference
  returns the reward in ``truncated`` for wsad moves).

Observation: ``{"image": ..., "direction": int, "mission": str}``, ``image``
what the agent's observation space (:mod:`ucap.core.observations`) says:

* ``full``: minigrid's ``FullyObsWrapper`` grid, ``W x H x 3`` uint8 (indexed
  ``[x, y]``, agent written as ``(10, 0, direction)``). The static encoding of
  the grid is cached and re-encoded only after an interaction (pickup, drop,
  toggle) can have changed it: moving never changes the grid;
* ``egocentric``: minigrid's own ``MiniGridEnv.gen_obs()['image']``, 7 x 7 x 3;
* ``pixels``: minigrid's ``get_frame(tile_size=8, agent_pov=True)``, 56 x 56 x 3
  RGB (``RGBImgPartialObsWrapper``'s image).

:meth:`EmbodiedMixin.full_grid` is the full grid whatever the agent sees: the
expert and the layout splits read the simulator, never the agent's view.
"""

from __future__ import annotations

import operator

import numpy as np
from gymnasium import spaces

from ucap.core.embodiments import NUM_PRIMITIVES, PRIMITIVES, Primitive, get_embodiment, move_offset
from ucap.core.grid import AGENT
from ucap.core.observations import FULL, TILE, frame_shape


class EmbodiedMixin:
    """Primitive-action dynamics and full observations for a MiniGridEnv subclass."""

    def _setup_embodiment(self, agent) -> None:
        """Call at the end of ``__init__``, once ``width``/``height`` are known."""
        self.embodiment = get_embodiment(agent)
        self.observation = self.embodiment.observation
        self.action_space = spaces.Discrete(NUM_PRIMITIVES)
        self.observation_space = spaces.Dict({
            "image": spaces.Box(0, 255, frame_shape(self.observation, (self.width, self.height)), dtype=np.uint8),
            "direction": spaces.Discrete(4),
            "mission": self.observation_space["mission"],
        })
        self._grid_code: np.ndarray | None = None
        self._action_mask = self.embodiment.action_vector().astype(np.int8)

    # --- gymnasium API -------------------------------------------------------

    def reset(self, *, seed=None, options=None):
        self._grid_code = None
        obs, info = super().reset(seed=seed, options=options)
        return obs, {**info, "action_mask": self._action_mask.copy()}

    def step(self, action):
        action = operator.index(action)  # ints and numpy ints; not floats or strings
        if not 0 <= action < NUM_PRIMITIVES:
            raise ValueError(f"action {action} is not a primitive action id (0..{NUM_PRIMITIVES - 1})")
        self.step_count += 1
        legal = action in self.embodiment.action_set
        if legal:
            self.apply_primitive(PRIMITIVES[action])
        reward, terminated = self._task_status(action)
        truncated = self.step_count >= self.max_steps
        info = {"legal": legal, "success": bool(terminated and reward > 0), "action_mask": self._action_mask.copy()}
        return self.gen_obs(), float(reward), bool(terminated), bool(truncated), info

    def gen_obs(self):
        """The agent's own observation (its embodiment's observation space)."""
        if getattr(self, "observation", FULL) == FULL:  # FULL also while minigrid's __init__ resets
            image = self.full_grid()
        elif self.observation == "egocentric":
            image = super().gen_obs()["image"]
        else:
            image = self.get_frame(tile_size=TILE, agent_pov=True)
        return {"image": image, "direction": int(self.agent_dir), "mission": self.mission}

    def full_grid(self) -> np.ndarray:
        """The whole grid as minigrid codes, the agent in its cell, whatever the agent sees."""
        if self._grid_code is None:
            self._grid_code = self.grid.encode()
        image = self._grid_code.copy()
        x, y = self.agent_pos
        image[x, y] = (AGENT, 0, self.agent_dir)
        return image

    # --- dynamics ------------------------------------------------------------

    def apply_primitive(self, prim: Primitive) -> None:
        """Apply one primitive action (legality is checked by ``step``)."""
        if prim.interaction is not None:
            self._interact(prim.interaction)
            return
        dx, dy, self.agent_dir = move_offset(prim, self.agent_dir)
        if prim.move is not None and self._can_enter(self.agent_pos[0] + dx, self.agent_pos[1] + dy):
            self.agent_pos = (int(self.agent_pos[0] + dx), int(self.agent_pos[1] + dy))

    def _can_enter(self, x: int, y: int) -> bool:
        if not (0 <= x < self.width and 0 <= y < self.height):
            return False
        cell = self.grid.get(x, y)
        return cell is None or cell.can_overlap()

    def _interact(self, kind: str) -> None:
        """minigrid's pickup / drop / toggle on the front cell."""
        fx, fy = (int(v) for v in self.front_pos)
        if not (0 <= fx < self.width and 0 <= fy < self.height):
            return
        cell = self.grid.get(fx, fy)
        if kind == "pickup":
            if cell is not None and cell.can_pickup() and self.carrying is None:
                self.carrying = cell
                self.carrying.cur_pos = np.array([-1, -1])
                self.grid.set(fx, fy, None)
        elif kind == "drop":
            if cell is None and self.carrying is not None:
                self.grid.set(fx, fy, self.carrying)
                self.carrying.cur_pos = np.array([fx, fy])
                self.carrying = None
        elif kind == "toggle":
            if cell is not None:
                cell.toggle(self, (fx, fy))
        self._grid_code = None

    def _task_status(self, action: int) -> tuple[float, bool]:
        """(reward, terminated) after a step; levels override this."""
        return 0.0, False
