"""Snapping planned frames before the IVD labels them (the ``--snap`` registry :data:`SNAPS`), and feasibility.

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
(:mod:`ucap.models.dynamics`: a learned model, or the hand-coded table of
:mod:`ucap.world.frames`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

import numpy as np

from ucap.core.embodiments import Embodiment
from ucap.core.grid import AGENT, DOOR, DOOR_CLOSED, DOOR_LOCKED, DOOR_OPEN
from ucap.world.frames import agent_cells, is_valid, pose_of, same_ignoring_hidden, static_layout_kept, under_agent

if TYPE_CHECKING:
    from ucap.models.dynamics import Dynamics



def feasible(before: np.ndarray, after: np.ndarray, embodiment: Embodiment, dynamics: "Dynamics") -> bool:
    """Is there a legal action of ``embodiment`` that turns ``before`` into ``after`` under ``dynamics``?"""
    if not (is_valid(before) and is_valid(after)):
        return False
    for action in embodiment.actions:
        nxt = dynamics.successor(before, action)
        if nxt is not None and same_ignoring_hidden(nxt, after):
            return True
    return False


def project(planned: np.ndarray, current: np.ndarray, dynamics: "Dynamics") -> np.ndarray:
    """Nearest valid grid to a planned frame: the current layout, with the planned agent pose and doors.

    The agent goes to the planned cell, among those ``dynamics`` says it can stand on, whose object code is
    closest to the agent's (or stays put if none is close), facing the planned direction clamped to 0..3;
    doors keep the planned open/closed state.
    """
    out = current.copy()
    (cx, cy), = agent_cells(current)
    out[cx, cy] = under_agent(current, cx, cy)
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


def _pose_gap(a: tuple[int, int, int], b: tuple[int, int, int]) -> int:
    """Cells between two poses plus quarter turns between their headings."""
    turns = (a[2] - b[2]) % 4
    return abs(a[0] - b[0]) + abs(a[1] - b[1]) + min(turns, 4 - turns)


def _pose_distance(a: np.ndarray, b: np.ndarray) -> int:
    """Cells between the agents, plus quarter turns between their headings, plus doors in another state."""
    doors = (a[..., 0] == DOOR) & (b[..., 0] == DOOR) & (a[..., 2] != b[..., 2])
    return _pose_gap(pose_of(a), pose_of(b)) + int(doors.sum())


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


def _cell_gap(a: tuple[int, int, int], b: tuple[int, int, int]) -> int:
    """Cells between two poses, whatever their headings."""
    return abs(a[0] - b[0]) + abs(a[1] - b[1])


def _shortest_to_nearest(step, start, goal, depth: int, gap=_pose_gap) -> list[int]:
    """The actions of the shortest chain (at most ``depth``) from pose ``start`` to the reachable pose nearest
    ``goal`` by ``gap`` (ties: the fewer actions, then the earlier found; none nearer than ``start``: [])."""
    best, best_actions = gap(start, goal), []
    seen, frontier = {start}, [(start, [])]
    for _ in range(depth):  # breadth-first: a pose found earlier is reached in no more actions
        next_frontier = []
        for here, actions in frontier:
            for action, nxt in step(here):
                if nxt in seen:
                    continue
                seen.add(nxt)
                path = actions + [action]
                if (found := gap(nxt, goal)) < best:
                    best, best_actions = found, path
                    if found == 0:  # the goal itself: nothing found later is nearer or shorter
                        return path
                next_frontier.append((nxt, path))
        frontier = next_frontier
    return best_actions


def reach_plan(plan: np.ndarray, current: np.ndarray, embodiment: Embodiment, dynamics: "Dynamics",
               depth: int = 8, cell: bool = False, memo: dict | None = None) -> np.ndarray:
    """A plan ``(H, X, Y, 3)`` replaced by the agent's shortest chain of legal actions (under ``dynamics``)
    to the reachable pose nearest the plan's last frame (ties: the fewer actions, then the earlier found).

    Where :func:`project_feasible` follows the plan one action at a time, this keeps only where the plan
    goes: an agent whose motion the planner imagines badly (a new action space) still gets there by its
    own moves. The search is breadth-first over the agent's poses, at most ``depth`` actions; the chain is
    cut or padded (with its last frame) to ``H`` frames. A plan that stays where the agent is falls back to
    :func:`project_feasible` (standing still never helps in GoTo). ``cell``: :func:`reach_cell_plan`.
    ``memo``: chains already found from one grid, by where they go (several candidate plans of one agent
    often end alike: :func:`snap_plans` passes one per call)."""
    goal, start = pose_of(plan[-1] if is_valid(plan[-1]) else project(plan[-1], current, dynamics)), pose_of(current)
    gap = _cell_gap if cell and goal[:2] != start[:2] else _pose_gap
    key = (current.tobytes(), goal, gap is _cell_gap, depth, len(plan), embodiment.id)
    if memo is None or key not in memo:
        best_actions = _shortest_to_nearest(dynamics.pose_steps(current, embodiment), start, goal, depth, gap)
        chain, frame = [], current
        for action in best_actions[:len(plan)]:
            frame = dynamics.successor(frame, action)
            chain.append(frame)
        found = np.stack(chain + [chain[-1]] * (len(plan) - len(chain))) if chain else None
        if memo is None:
            return project_feasible(plan, current, embodiment, dynamics) if found is None else found
        memo[key] = found
    return project_feasible(plan, current, embodiment, dynamics) if memo[key] is None else memo[key].copy()


def reach_cell_plan(plan: np.ndarray, current: np.ndarray, embodiment: Embodiment, dynamics: "Dynamics",
                    depth: int = 8, memo: dict | None = None) -> np.ndarray:
    """:func:`reach_plan` to the plan's last *cell*, in whatever heading the agent's shortest chain arrives:
    with ``reach``, successive plans that end on one cell with other headings each cost the agent a turn
    (docs/experiments/attribution.md: 44 of 49 lost episodes turned in place). The heading counts only when
    the plan ends on the agent's own cell: then a turn is all it asks (to face the goal, at the end)."""
    return reach_plan(plan, current, embodiment, dynamics, depth, cell=True, memo=memo)


def _project_plan(plan: np.ndarray, current: np.ndarray, embodiment: Embodiment, dynamics: "Dynamics") -> np.ndarray:
    return np.stack([project(frame, current, dynamics) for frame in plan])


@dataclass(frozen=True)
class Snap:
    """One ``--snap``: what it does (its help), and ``apply(plan, current, embodiment, dynamics) -> plan``
    (None: the plan as sampled, which needs no dynamics)."""

    help: str
    apply: Callable[..., np.ndarray] | None
    memo: bool = False  # ``apply`` takes ``memo=``: a dict shared by the plans of one call of :func:`snap_plans`


#: ``--snap`` name -> :class:`Snap`. A new way of snapping plans is one entry here.
SNAPS: dict[str, Snap] = {
    "none": Snap("round the planned codes", None),
    "project": Snap("snap each planned frame to the nearest valid grid", _project_plan),
    "feasible": Snap("snap the plan to the nearest chain of states the agent reaches one legal action at a time",
                     project_feasible),
    "reach": Snap("replace it by the agent's shortest chain of legal actions to the pose nearest the plan's last "
                  "frame", reach_plan, memo=True),
    "reach_cell": Snap("as reach, to the plan's last cell in any heading (the heading counts only where the plan "
                       "ends on the agent's own cell: a turn)", reach_cell_plan, memo=True),
}


def snap_help() -> str:
    return "; ".join(f"{name}: {snap.help}" for name, snap in SNAPS.items())


def needs_dynamics(snap: str) -> bool:
    """Whether ``snap`` asks a dynamics model what the agent's actions do."""
    return SNAPS[snap].apply is not None


def snap_plans(planned: np.ndarray, current: np.ndarray, snap: str, embodiment, dynamics: "Dynamics | None"
               ) -> np.ndarray:
    """Plans ``(B, H, X, Y, 3)`` from current grids ``(B, X, Y, 3)``, snapped as ``snap`` says, under
    ``dynamics``."""
    apply = SNAPS[snap].apply
    if apply is None:
        return planned
    shared = {"memo": {}} if SNAPS[snap].memo else {}
    return np.stack([apply(plan, c, embodiment, dynamics, **shared) for plan, c in zip(planned, current)])
