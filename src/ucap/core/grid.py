"""Grid cell codes, the networks' view of grids, and the action ids grid code refers to.

A grid is ``(X, Y, 3)`` uint8: per cell minigrid's object, colour and state
codes, with the agent written into its cell as ``(AGENT, 0, direction)``.
Every code comes from :mod:`minigrid.core.constants`, so ucap and minigrid
cannot disagree. torch is imported where it is used, so the environments,
the expert and data generation stay free of it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from minigrid.core.constants import COLOR_TO_IDX, OBJECT_TO_IDX, STATE_TO_IDX

from ucap.core.embodiments import PRIMITIVE_BY_NAME

if TYPE_CHECKING:
    import numpy as np
    import torch

UNSEEN, EMPTY, WALL, FLOOR, DOOR, KEY, BALL, BOX, GOAL, LAVA, AGENT = (
    OBJECT_TO_IDX[name] for name in
    ("unseen", "empty", "wall", "floor", "door", "key", "ball", "box", "goal", "lava", "agent"))
DOOR_OPEN, DOOR_CLOSED, DOOR_LOCKED = (STATE_TO_IDX[name] for name in ("open", "closed", "locked"))
MAX_OBJECT, MAX_COLOR, MAX_STATE = (max(codes.values()) for codes in (OBJECT_TO_IDX, COLOR_TO_IDX, STATE_TO_IDX))
#: Objects an agent can move onto (and an open door); lava is left out, no level has any.
ENTERABLE = (EMPTY, FLOOR, GOAL)
#: Cell objects an agent can stand on (the agent's own cell is free too).
FREE_OBJECTS = (*ENTERABLE, AGENT)

#: Primitive actions that code tests for by id.
DROP, TOGGLE, DONE = (PRIMITIVE_BY_NAME[name].id for name in ("drop", "toggle", "done"))


def normalize(frames: torch.Tensor | np.ndarray) -> torch.Tensor:
    """uint8 grids ``(..., T, X, Y, 3)`` -> float ``(..., 3, T, X, Y)`` in about [-1, 1]."""
    import torch

    x = (torch.as_tensor(frames).float() - 5.0) / 5.0
    return x.movedim(-1, -4)


def denormalize(x: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`normalize`, rounded to the nearest code: ``(..., 3, T, X, Y) -> uint8 (..., T, X, Y, 3)``."""
    import torch

    codes = torch.round(x.float() * 5.0 + 5.0).clamp(0, 255).to(torch.uint8)
    return codes.movedim(-4, -1)


def agent_pose(codes: torch.Tensor) -> torch.Tensor:
    """One-hot agent direction at the agent's cell, ``(B, 4, X, Y)``, from grids ``(B, X, Y, 3)``.

    In the codes a turn changes one number by 1 only; as a one-hot it is a
    whole feature map, which a network picks up in a fraction of the steps.
    """
    import torch.nn.functional as F

    is_agent = codes[..., 0] == AGENT
    pose = F.one_hot(codes[..., 2].long().clamp(0, 3), 4).float() * is_agent[..., None]
    return pose.permute(0, 3, 1, 2)


def agent_pose_normalized(x: torch.Tensor) -> torch.Tensor:
    """:func:`agent_pose` of normalised frames ``(B, 3, X, Y)`` (codes rounded, as the IVD sees plans)."""
    return agent_pose(denormalize(x[:, :, None])[:, 0])
