"""Frames, the grids the planner imagines: validity, layout, the agent's pose, and the true dynamics.

A frame is a ``(X, Y, 3)`` grid of object, colour and state codes
(:mod:`ucap.core.grid`). The true dynamics on frames (:func:`step_frame`,
:func:`pose_steps`) are the hand-coded primitive table in frame form: moves
check only their destination, wsad turns when blocked, toggle opens or closes
an unlocked door and opens a box; a test checks them against the real
environment. They are hand-written knowledge: the expert, data generation and
``--dynamics true`` use them, the default learned UCAP does not.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ucap.core.embodiments import PRIMITIVES, Embodiment, move_offset
from ucap.core.grid import (
    AGENT,
    BOX,
    DOOR,
    DOOR_LOCKED,
    DOOR_OPEN,
    EMPTY,
    ENTERABLE,
    MAX_COLOR,
    MAX_OBJECT,
    MAX_STATE,
    WALL,
)

if TYPE_CHECKING:
    pass


def agent_cells(frame: np.ndarray) -> np.ndarray:
    """``(k, 2)`` positions of cells whose object code is the agent's."""
    return np.argwhere(frame[..., 0] == AGENT)


def is_valid(frame: np.ndarray) -> bool:
    """Known object/colour/state codes everywhere and exactly one well-formed agent."""
    obj, color, state = frame[..., 0], frame[..., 1], frame[..., 2]
    agents = agent_cells(frame)
    if len(agents) != 1:
        return False
    x, y = agents[0]
    if color[x, y] != 0 or state[x, y] > 3:
        return False
    rest = obj != AGENT
    if (obj[rest] > MAX_OBJECT).any() or (obj[rest] == 0).any() or (color[rest] > MAX_COLOR).any():
        return False
    plain = rest & (obj != DOOR)
    empty = rest & (obj == EMPTY)
    return bool((state[plain] == 0).all() and (color[empty] == 0).all() and (state[rest] <= MAX_STATE).all())


def valid_frames(frames: np.ndarray) -> np.ndarray:
    """:func:`is_valid` of every frame of ``frames (..., X, Y, 3)`` at once -> a bool array ``(...)``."""
    obj, color, state = frames[..., 0], frames[..., 1], frames[..., 2]
    agent = obj == AGENT
    one = agent.sum((-2, -1)) == 1
    bad = agent & ((color != 0) | (state > 3))
    rest = ~agent
    bad |= rest & ((obj > MAX_OBJECT) | (obj == 0) | (color > MAX_COLOR) | (state > MAX_STATE))
    bad |= rest & (obj != DOOR) & (state != 0)
    bad |= rest & (obj == EMPTY) & (color != 0)
    return one & ~bad.any((-2, -1))


def poses_of(frames: np.ndarray) -> np.ndarray:
    """``(..., 3)``: the ``(x, y, direction)`` of the (first) agent of every frame of ``frames (..., X, Y, 3)``;
    meaningless where a frame has no agent (:func:`valid_frames` says where)."""
    width, height = frames.shape[-3:-1]
    flat = frames.reshape(*frames.shape[:-3], width * height, 3)
    cell = np.argmax(flat[..., 0] == AGENT, axis=-1)
    direction = np.take_along_axis(flat[..., 2], cell[..., None], axis=-1)[..., 0]
    return np.stack([cell // height, cell % height, direction], axis=-1).astype(np.int64)


def static_layout_kept(frame: np.ndarray, reference: np.ndarray) -> bool:
    """Everything but the agent (and doors' open/closed state) equals ``reference``."""
    mask = (frame[..., 0] != AGENT) & (reference[..., 0] != AGENT)
    same = frame[..., :2] == reference[..., :2]
    doors = reference[..., 0] == DOOR
    same_state = (frame[..., 2] == reference[..., 2]) | doors
    return bool((same.all(-1) & same_state)[mask].all())


def step_frame(frame: np.ndarray, action: int) -> np.ndarray | None:
    """The true successor of a *valid* frame under one primitive action (None if not modelled).

    Models moves, turns, toggling doors and no-ops; pickup/drop change
    carried objects, which frames do not show, so they are not modelled.
    """
    prim = PRIMITIVES[action]
    (x, y), = agent_cells(frame)
    direction = int(frame[x, y, 2])
    out = frame.copy()
    width, height = frame.shape[:2]
    if prim.interaction == "toggle":
        dx, dy, _ = move_offset(PRIMITIVES[2], direction)  # the front cell
        fx, fy = x + dx, y + dy
        if 0 <= fx < width and 0 <= fy < height:
            if out[fx, fy, 0] == DOOR and out[fx, fy, 2] != DOOR_LOCKED:
                out[fx, fy, 2] = 1 - out[fx, fy, 2]
            elif out[fx, fy, 0] == BOX:  # minigrid's toggle opens a box, leaving its (empty) contents
                out[fx, fy] = (EMPTY, 0, 0)
        return out
    if prim.interaction is not None:
        return None
    dx, dy, new_dir = move_offset(prim, direction)
    out[x, y, 2] = new_dir
    if prim.move is not None:
        tx, ty = x + dx, y + dy
        inside = 0 <= tx < width and 0 <= ty < height
        if inside and (out[tx, ty, 0] in ENTERABLE or (out[tx, ty, 0] == DOOR and out[tx, ty, 2] == DOOR_OPEN)):
            below = under_agent(frame, x, y)
            out[tx, ty] = (AGENT, 0, new_dir)
            out[x, y] = below
    return out


def under_agent(frame: np.ndarray, x: int, y: int) -> np.ndarray:
    """What the agent's cell holds when the agent leaves it. Frames hide it: an open door if the
    cell sits in a wall line between rooms (walls on two opposite sides), else empty floor."""
    width, height = frame.shape[:2]

    def wall(i, j):
        return not (0 <= i < width and 0 <= j < height) or frame[i, j, 0] == WALL

    if (wall(x - 1, y) and wall(x + 1, y)) or (wall(x, y - 1) and wall(x, y + 1)):
        return np.array([DOOR, door_color(frame, x, y), DOOR_OPEN], dtype=frame.dtype)
    return np.array([EMPTY, 0, 0], dtype=frame.dtype)


def door_color(frame: np.ndarray, x: int, y: int) -> int:
    return int(frame[x, y, 1]) if frame[x, y, 0] == DOOR else 0


def same_ignoring_hidden(a: np.ndarray, b: np.ndarray) -> bool:
    """Equal, except that the colour of a door the agent just left cannot be known from frames."""
    diff = a != b
    if not diff.any():
        return True
    cells = np.argwhere(diff.any(-1))
    return all(a[x, y, 0] == DOOR and b[x, y, 0] == DOOR and a[x, y, 2] == b[x, y, 2] for x, y in cells)


def pose_of(frame: np.ndarray) -> tuple[int, int, int]:
    """The agent's ``(x, y, direction)`` in a valid frame."""
    (x, y), = agent_cells(frame)
    return int(x), int(y), int(frame[x, y, 2])


def pose_steps(frame: np.ndarray, embodiment: Embodiment):
    """``step(pose) -> [(action, next pose), ...]``: the agent's moves and turns that change its pose, over the
    frame's layout (the hand-coded table of :func:`step_frame`, for the agent's pose alone)."""
    width, height = frame.shape[:2]
    free = np.isin(frame[..., 0], ENTERABLE) | ((frame[..., 0] == DOOR) & (frame[..., 2] == DOOR_OPEN))
    x, y, _ = pose_of(frame)
    free[x, y] = True
    moving = [(a, PRIMITIVES[a]) for a in embodiment.actions if PRIMITIVES[a].is_navigation]

    def step(pose):
        x, y, direction = pose
        out = []
        for action, prim in moving:
            dx, dy, new_dir = move_offset(prim, direction)
            tx, ty = x + dx, y + dy
            nxt = (tx, ty, new_dir) if prim.move is not None and 0 <= tx < width and 0 <= ty < height \
                and free[tx, ty] else (x, y, new_dir)
            if nxt != pose:
                out.append((action, nxt))
        return out

    return step


