"""How one of several candidate plans is chosen (``--choose``): ``vote``, ``route`` and ``grounded``.

``--choose grounded``: of several candidate plans, the one whose chain ends nearest the planner's own grounded
goal, by the learned dynamics.

Why: every episode UCAP lost on validation layouts was first wasted by a plan that did not end on a shortest
path to the goal, while the planner's grounding stage (the network's own head, learned) picked the right cell
at that step 49 times of 49 (docs/experiments/attribution.md). So the planner still proposes the plans (its
candidates, each from its own noise) and its grounding, with the learned dynamics, ranks them: nothing true
or hand-written is read. Unlike ``--learned-path`` (a ceiling that plans nothing), a step can only go where
one of the planner's candidates goes.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from ucap.core.embodiments import DIR_VECTORS, Embodiment
from ucap.world.frames import agent_cells, pose_of, poses_of, under_agent, valid_frames

INF = math.inf


def goal_distances(frame: np.ndarray, embodiment: Embodiment, goal, dynamics) -> dict:
    """Per pose of the agent over ``frame``'s layout, the fewest of its actions to face ``goal`` under
    ``dynamics`` (a breadth-first search backward from the poses that face it; poses that cannot reach it,
    and cells the agent cannot stand on, are absent)."""
    free = np.asarray(dynamics.enterable(frame)).copy()
    (x, y), = agent_cells(frame)
    free[x, y] = True
    poses = [(int(i), int(j), d) for i, j in np.argwhere(free) for d in range(4)]
    step = dynamics.pose_steps(frame, embodiment)
    back: dict = {}
    for pose in poses:
        for _, nxt in step(pose):
            back.setdefault(nxt, []).append(pose)
    gx, gy = int(goal[0]), int(goal[1])
    dist = {p: 0 for p in poses if (p[0] + DIR_VECTORS[p[2]][0], p[1] + DIR_VECTORS[p[2]][1]) == (gx, gy)}
    frontier = deque(dist)
    while frontier:
        here = frontier.popleft()
        for prev in back.get(here, ()):
            if prev not in dist:
                dist[prev] = dist[here] + 1
                frontier.append(prev)
    return dist


class GoalDistances:
    """:func:`goal_distances` remembered per layout, goal and agent: an episode's layout stays (only the agent
    moves), so the search runs once an episode, not at every replanning. The distances never depend on where
    the agent stands, as long as the cell under it is one the dynamics say it can enter (always, in practice);
    where it is not, they are searched again."""

    def __init__(self, dynamics, size: int = 512):
        self.dynamics, self.size, self.memo = dynamics, size, {}

    def __call__(self, frame: np.ndarray, embodiment: Embodiment, goal) -> dict:
        (x, y), = agent_cells(frame)
        layout = frame.copy()
        layout[x, y] = under_agent(frame, x, y)
        key = (layout.tobytes(), int(goal[0]), int(goal[1]), embodiment.id)
        if key not in self.memo:
            if not self.dynamics.enterable(layout)[x, y]:
                return goal_distances(frame, embodiment, goal, self.dynamics)
            if len(self.memo) >= self.size:
                self.memo.pop(next(iter(self.memo)))  # the oldest
            self.memo[key] = goal_distances(frame, embodiment, goal, self.dynamics)
        return self.memo[key]


def plan_scores(plans: np.ndarray, current: np.ndarray, dist: dict) -> list[tuple[float, int]]:
    """Per plan of ``plans (K, H, X, Y, 3)``: ``(distance of its last pose to the goal, actions until it is
    first there)``; an invalid last frame is infinitely far, and a plan that never leaves the agent's pose
    scores as far as the agent is."""
    valid, poses = valid_frames(plans), poses_of(plans)
    now = pose_of(current)
    scores = []
    for ok, pose in zip(valid, poses):
        if not ok[-1]:
            scores.append((INF, len(ok)))
            continue
        end = tuple(int(v) for v in pose[-1])
        steps = 0 if end == now else int(np.argmax(ok & (pose == pose[-1]).all(-1))) + 1
        scores.append((dist.get(end, INF), steps))
    return scores


def predicted_outcome(plans: np.ndarray, current: np.ndarray, ivd, dynamics) -> np.ndarray:
    """Plans ``(N, H, X, Y, 3)`` from grids ``(N, X, Y, 3)`` -> the frames their IVD labels lead to, one action
    after another, by ``dynamics`` (an action it does not know leaves the frame as it was)."""
    chain = np.concatenate([current[:, None], plans], axis=1)
    labels = [ivd.predict(chain[:, k], chain[:, k + 1]) for k in range(plans.shape[1])]
    out = np.empty_like(plans)
    for n, frame in enumerate(current):
        for k in range(plans.shape[1]):
            nxt = dynamics.successor(frame, int(labels[k][n]))
            frame = frame if nxt is None else nxt
            out[n, k] = frame
    return out


def grounded_candidate(candidates: np.ndarray, current: np.ndarray, goals: np.ndarray, embodiment: Embodiment,
                       dynamics, ivd=None, distances: GoalDistances | None = None) -> np.ndarray:
    """Of each env's candidate plans ``(B, K, H, X, Y, 3)`` (snapped, or as sampled), the one whose last pose is
    fewest actions from facing the env's grounded goal ``goals (B, 2)`` under ``dynamics``, ties to the one
    that gets there in fewer actions, then to the earlier candidate -> ``(B, H, X, Y, 3)``. With ``ivd``
    (plans run as sampled, ``--snap none``: their frames may be ones no action reaches) each plan is scored
    by where its IVD's actions take the agent (:func:`predicted_outcome`), not by the frames it imagines.
    ``distances``: a :class:`GoalDistances` kept across replannings (default: searched afresh)."""
    b, k = candidates.shape[:2]
    scored = candidates if ivd is None else predicted_outcome(
        candidates.reshape(b * k, *candidates.shape[2:]), np.repeat(current, k, 0), ivd, dynamics
    ).reshape(candidates.shape)
    distances = distances or GoalDistances(dynamics)
    best = []
    for plans_k, now, goal in zip(scored, current, goals):
        scores = plan_scores(plans_k, now, distances(now, embodiment, goal))
        best.append(min(range(len(scores)), key=lambda j: scores[j]))
    return candidates[np.arange(len(candidates)), best]


def voted_candidate(candidates: np.ndarray, executed: int) -> np.ndarray:
    """Of each env's candidate plans ``(B, K, H, X, Y, 3)``, one whose first ``executed`` frames (what will run)
    the most candidates share (ties go to the group that appears first) -> ``(B, H, X, Y, 3)``."""
    best = []
    for plans_k in candidates:
        keys = [plan[:executed].tobytes() for plan in plans_k]
        best.append(max(range(len(keys)), key=lambda j: (keys.count(keys[j]), -keys.index(keys[j]))))
    return candidates[np.arange(len(candidates)), best]


def nearest_candidate(candidates: np.ndarray, distances: np.ndarray) -> np.ndarray:
    """Of each env's candidate plans ``(B, K, H, X, Y, 3)``, the one whose frames put the agent nearest the
    object by a route map ``(B, X, Y)`` (mean over its frames; a frame without exactly one agent counts as
    infinitely far; ties go to the earlier candidate) -> ``(B, H, X, Y, 3)``."""
    def score(plan, distance):
        cells = [agent_cells(frame) for frame in plan]
        return np.mean([distance[tuple(c[0])] if len(c) == 1 else np.inf for c in cells])

    best = [int(np.argmin([score(plan, d) for plan in plans_k])) for plans_k, d in zip(candidates, distances)]
    return candidates[np.arange(len(candidates)), best]
