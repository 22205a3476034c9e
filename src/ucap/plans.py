"""Planned frames: validity, projection onto valid grids, and per-transition diagnostics.

A diffusion planner imagines grids; nothing forces them to be grids an agent
could be in, or ones this agent could reach in one action. :func:`project` maps
a frame to the nearest valid grid; :func:`project_feasible` maps a whole plan
to the nearest chain of states the agent can reach one legal action at a time;
:func:`reach_plan` keeps only where the plan ends and gets there by the agent's
shortest chain of legal actions (a search over its poses, like the expert's).
These functions say how far a plan is from the truth, per planned transition
``p_k -> p_{k+1}`` (``p_0`` is the real current grid):

* **valid**: ``p_{k+1}`` decodes to a grid with known codes and exactly one agent;
* **static**: the layout (walls, objects, doors' kind and colour) is the one of
  the real current grid: nothing appeared, vanished or moved but the agent;
* **feasible**: some legal action of *this* agent turns ``p_k`` into
  ``p_{k+1}`` under the method's dynamics -- what agent conditioning is for;
* **executed**: after the IVD's action, the real grid equals ``p_{k+1}``.

Whatever needs "what does this action do" takes a ``dynamics``
(:mod:`ucap.dynamics`: a learned model, or the hand-coded table). The
hand-coded table lives here too (:func:`step_frame`, :func:`_pose_steps`): the
frame-level form of the environment's step (moves check only their
destination, wsad turns when blocked, toggle opens or closes an unlocked door
and opens a box); a test checks it against the real environment.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ucap.embodiments import PRIMITIVES, Embodiment, move_offset
from ucap.grid import (AGENT, BOX, DOOR, DOOR_CLOSED, DOOR_LOCKED, DOOR_OPEN, EMPTY, ENTERABLE, MAX_COLOR, MAX_OBJECT,
                       MAX_STATE, WALL)

if TYPE_CHECKING:
    from ucap.dynamics import Dynamics

#: What happens to planned frames before the IVD labels them: ``none`` rounds the planned codes,
#: ``project`` snaps each frame to the nearest valid grid (:func:`project`), ``feasible`` snaps the plan
#: to the nearest chain of one-legal-action successors (:func:`project_feasible`), ``reach`` replaces it by
#: the agent's shortest legal chain to where it ends (:func:`reach_plan`).
SNAPS = ("none", "project", "feasible", "reach")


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
            below = _under_agent(frame, x, y)
            out[tx, ty] = (AGENT, 0, new_dir)
            out[x, y] = below
    return out


def _under_agent(frame: np.ndarray, x: int, y: int) -> np.ndarray:
    """What the agent's cell holds when the agent leaves it. Frames hide it: an open door if the
    cell sits in a wall line between rooms (walls on two opposite sides), else empty floor."""
    width, height = frame.shape[:2]

    def wall(i, j):
        return not (0 <= i < width and 0 <= j < height) or frame[i, j, 0] == WALL

    if (wall(x - 1, y) and wall(x + 1, y)) or (wall(x, y - 1) and wall(x, y + 1)):
        return np.array([DOOR, _door_color(frame, x, y), DOOR_OPEN], dtype=frame.dtype)
    return np.array([EMPTY, 0, 0], dtype=frame.dtype)


def _door_color(frame: np.ndarray, x: int, y: int) -> int:
    return int(frame[x, y, 1]) if frame[x, y, 0] == DOOR else 0


def feasible(before: np.ndarray, after: np.ndarray, embodiment: Embodiment, dynamics: "Dynamics") -> bool:
    """Is there a legal action of ``embodiment`` that turns ``before`` into ``after`` under ``dynamics``?"""
    if not (is_valid(before) and is_valid(after)):
        return False
    for action in embodiment.actions:
        nxt = dynamics.successor(before, action)
        if nxt is not None and same_ignoring_hidden(nxt, after):
            return True
    return False


def same_ignoring_hidden(a: np.ndarray, b: np.ndarray) -> bool:
    """Equal, except that the colour of a door the agent just left cannot be known from frames."""
    diff = a != b
    if not diff.any():
        return True
    cells = np.argwhere(diff.any(-1))
    return all(a[x, y, 0] == DOOR and b[x, y, 0] == DOOR and a[x, y, 2] == b[x, y, 2] for x, y in cells)


def project(planned: np.ndarray, current: np.ndarray, dynamics: "Dynamics") -> np.ndarray:
    """Nearest valid grid to a planned frame: the current layout, with the planned agent pose and doors.

    The agent goes to the planned cell, among those ``dynamics`` says it can stand on, whose object code is
    closest to the agent's (or stays put if none is close), facing the planned direction clamped to 0..3;
    doors keep the planned open/closed state.
    """
    out = current.copy()
    (cx, cy), = agent_cells(current)
    out[cx, cy] = _under_agent(current, cx, cy)
    doors = out[..., 0] == DOOR
    planned_state = np.clip(planned[..., 2], DOOR_OPEN, DOOR_CLOSED)
    out[..., 2] = np.where(doors & (out[..., 2] != DOOR_LOCKED), planned_state, out[..., 2])
    closeness = np.abs(planned[..., 0].astype(int) - AGENT)
    closeness = np.where(dynamics.enterable(out), closeness, 99)
    x, y = np.unravel_index(np.argmin(closeness), closeness.shape)
    if closeness[x, y] > 2:
        x, y = cx, cy
    direction = int(np.clip(planned[x, y, 2], 0, 3)) if planned[x, y, 0] == AGENT else int(current[cx, cy, 2])
    out[x, y] = (AGENT, 0, direction)
    return out


def _pose(frame: np.ndarray) -> tuple[int, int, int]:
    """The agent's ``(x, y, direction)`` in a valid frame."""
    (x, y), = agent_cells(frame)
    return int(x), int(y), int(frame[x, y, 2])


def _pose_gap(a: tuple[int, int, int], b: tuple[int, int, int]) -> int:
    """Cells between two poses plus quarter turns between their headings."""
    turns = (a[2] - b[2]) % 4
    return abs(a[0] - b[0]) + abs(a[1] - b[1]) + min(turns, 4 - turns)


def _pose_distance(a: np.ndarray, b: np.ndarray) -> int:
    """Cells between the agents, plus quarter turns between their headings, plus doors in another state."""
    doors = (a[..., 0] == DOOR) & (b[..., 0] == DOOR) & (a[..., 2] != b[..., 2])
    return _pose_gap(_pose(a), _pose(b)) + int(doors.sum())


def nearest_successor(before: np.ndarray, planned: np.ndarray, embodiment: Embodiment,
                      dynamics: "Dynamics") -> np.ndarray:
    """Of the frames one legal action of ``embodiment`` leads to from ``before`` under ``dynamics``, the one
    closest to ``planned`` (ties go to the earlier action in the agent's action order; none known: ``before``).

    Successors equal to ``before`` (a blocked move) are left out while another exists: standing
    still never helps in GoTo, and the IVD can only label it with an arbitrary no-op, which may
    be ``pickup`` or ``toggle`` and change the world. So are successors that change the layout
    (toggling a box destroys it).
    """
    successors = [nxt for a in embodiment.actions if (nxt := dynamics.successor(before, a)) is not None]
    moving = [nxt for nxt in successors if not np.array_equal(nxt, before) and static_layout_kept(nxt, before)]
    return min(moving or successors or [before], key=lambda nxt: _pose_distance(nxt, planned))


def project_feasible(plan: np.ndarray, current: np.ndarray, embodiment: Embodiment,
                     dynamics: "Dynamics") -> np.ndarray:
    """A plan ``(H, X, Y, 3)`` made feasible for the agent: each frame becomes the successor of the
    previous (projected) frame nearest to it, so every planned transition is one legal action.

    This uses ``dynamics`` (what each of the agent's actions does), not the IVD: the IVD still
    labels the projected transitions. Invalid planned frames are first projected onto valid grids.
    """
    out, before = [], current
    for frame in plan:
        if not is_valid(frame):
            frame = project(frame, current, dynamics)
        before = nearest_successor(before, frame, embodiment, dynamics)
        out.append(before)
    return np.stack(out)


def _pose_steps(frame: np.ndarray, embodiment: Embodiment):
    """``step(pose) -> [(action, next pose), ...]``: the agent's moves and turns that change its pose, over the
    frame's layout (the hand-coded table of :func:`step_frame`, for the agent's pose alone)."""
    width, height = frame.shape[:2]
    free = np.isin(frame[..., 0], ENTERABLE) | ((frame[..., 0] == DOOR) & (frame[..., 2] == DOOR_OPEN))
    x, y, _ = _pose(frame)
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


def reach_plan(plan: np.ndarray, current: np.ndarray, embodiment: Embodiment, dynamics: "Dynamics",
               depth: int = 8) -> np.ndarray:
    """A plan ``(H, X, Y, 3)`` replaced by the agent's shortest chain of legal actions (under ``dynamics``)
    to the reachable pose nearest the plan's last frame (ties: the fewer actions, then the earlier found).

    Where :func:`project_feasible` follows the plan one action at a time, this keeps only where the plan
    goes: an agent whose motion the planner imagines badly (a new action space) still gets there by its
    own moves. The search is breadth-first over the agent's poses, at most ``depth`` actions; the chain is
    cut or padded (with its last frame) to ``H`` frames. A plan that stays where the agent is falls back to
    :func:`project_feasible` (standing still never helps in GoTo)."""
    goal = _pose(plan[-1] if is_valid(plan[-1]) else project(plan[-1], current, dynamics))
    step = dynamics.pose_steps(current, embodiment)
    start = _pose(current)
    best, best_actions = _pose_gap(start, goal), []
    seen, frontier = {start}, [(start, [])]
    for _ in range(depth):  # breadth-first: a pose found earlier is reached in no more actions
        next_frontier = []
        for pose, actions in frontier:
            for action, nxt in step(pose):
                if nxt in seen:
                    continue
                seen.add(nxt)
                path = actions + [action]
                if (gap := _pose_gap(nxt, goal)) < best:
                    best, best_actions = gap, path
                next_frontier.append((nxt, path))
        frontier = next_frontier
    if not best_actions:
        return project_feasible(plan, current, embodiment, dynamics)
    chain, frame = [], current
    for action in best_actions[:len(plan)]:
        frame = dynamics.successor(frame, action)
        chain.append(frame)
    return np.stack(chain + [chain[-1]] * (len(plan) - len(chain)))
