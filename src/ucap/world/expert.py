"""Shortest-path expert for any embodiment.

The expert searches the agent's state space -- position, direction, and the
open/closed state of every unlocked door -- using only the agent's legal
moves, turns and ``toggle``, every action costing 1. The goal is any state
whose front cell holds an object matching the instruction. Objects are fixed
obstacles: the expert never picks up, drops or toggles anything but doors
(minigrid's toggle of a box destroys it, which could open a shortcut), so a
plan never rearranges the world.

Search is A* with a heuristic that is exact for door-free levels: the
distance to the goal in a *relaxed* graph where every move into an unlocked
door may either succeed (door open) or be blocked (door closed), with toggles
free. Every real transition is an edge of the relaxed graph, so the heuristic
never overestimates and is consistent: the plan is a shortest one. On the 8x8
levels A* then walks straight down the optimal path; in the maze it explores
only around it. Ties are broken by the agent's action order and then
first-in-first-out, so the same layout always gives the same plan.

The reference expert searches (x, y, direction) only and so cannot open doors
for agents without ``forward``; this one can (the authors' code).
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ucap.core.embodiments import DIR_VECTORS, PRIMITIVES, Embodiment, get_embodiment, move_offset
from ucap.core.errors import UcapError
from ucap.core.grid import DONE, DOOR, DOOR_LOCKED, DOOR_OPEN, FREE_OBJECTS, TOGGLE


@dataclass
class _Tables:
    """Transition tables of one layout for one embodiment, over states ``cell * 4 + dir``."""

    actions: list[int]            # global primitive ids searched, in tie-break order
    succ_open: list[list[int]]    # successor when the destination door (if any) is open
    succ_closed: list[list[int]]  # successor when it is closed (the move is blocked)
    door_of: list[list[int]]      # index of the door the move enters, or -1
    toggle_door: list[int] | None  # door in front of each state, or -1 (None: no toggle)
    heuristic: list[float]
    initial_mask: int


def _tables(image: np.ndarray, targets: Sequence[tuple[int, int]], emb: Embodiment) -> _Tables:
    width, height = image.shape[:2]
    obj, state = image[..., 0], image[..., 2]
    unlocked_door = (obj == DOOR) & (state != DOOR_LOCKED)
    door_cells = np.argwhere(unlocked_door)                  # (x, y) rows, in a fixed order
    door_index = np.full((width, height), -1, dtype=np.int64)
    door_index[tuple(door_cells.T)] = np.arange(len(door_cells))
    initial_mask = sum(1 << i for i, (x, y) in enumerate(door_cells) if state[x, y] == DOOR_OPEN)
    free = np.isin(obj, FREE_OBJECTS)

    xs, ys, ds = np.meshgrid(np.arange(width), np.arange(height), np.arange(4), indexing="ij")
    xs, ys, ds = xs.ravel(), ys.ravel(), ds.ravel()          # state s = (x * height + y) * 4 + d

    def encode(x, y, d):
        return (x * height + y) * 4 + d

    def inside(x, y):
        return (x >= 0) & (x < width) & (y >= 0) & (y < height)

    actions, succ_open, succ_closed, door_of = [], [], [], []
    for a in emb.actions:
        prim = PRIMITIVES[a]
        if not prim.is_navigation:
            continue
        offsets = np.array([move_offset(prim, d) for d in range(4)])  # (4, 3): dx, dy, new dir
        dx, dy, nd = offsets[ds].T
        stay = encode(xs, ys, nd)
        if prim.move is None:
            opened = closed = stay
            door = np.full_like(stay, -1)
        else:
            tx, ty = xs + dx, ys + dy
            ok = inside(tx, ty)
            cx, cy = np.where(ok, tx, 0), np.where(ok, ty, 0)
            enter_free = ok & free[cx, cy]
            door = np.where(ok, door_index[cx, cy], -1)
            opened = np.where(enter_free | (door >= 0), encode(cx, cy, nd), stay)
            closed = np.where(enter_free, encode(cx, cy, nd), stay)
        actions.append(a)
        succ_open.append(opened)
        succ_closed.append(closed)
        door_of.append(door)

    toggle_door = None
    if TOGGLE in emb.action_set and len(door_cells):
        fx = xs + np.array([v[0] for v in DIR_VECTORS])[ds]
        fy = ys + np.array([v[1] for v in DIR_VECTORS])[ds]
        ok = inside(fx, fy)
        toggle_door = np.where(ok, door_index[np.where(ok, fx, 0), np.where(ok, fy, 0)], -1).tolist()

    # Goal: the front cell is a target.
    target_grid = np.zeros((width, height), dtype=bool)
    for x, y in targets:
        target_grid[x, y] = True
    fx = xs + np.array([v[0] for v in DIR_VECTORS])[ds]
    fy = ys + np.array([v[1] for v in DIR_VECTORS])[ds]
    ok = inside(fx, fy)
    goal = ok & target_grid[np.where(ok, fx, 0), np.where(ok, fy, 0)]

    heuristic = _relaxed_distance(goal, np.stack(succ_open + succ_closed, axis=1) if actions else None)
    return _Tables(actions, [s.tolist() for s in succ_open], [s.tolist() for s in succ_closed],
                   [d.tolist() for d in door_of], toggle_door, heuristic.tolist(), initial_mask)


def _relaxed_distance(goal: np.ndarray, successors: np.ndarray | None) -> np.ndarray:
    """Distance to the goal in the relaxed graph, by Bellman iteration to the fixpoint."""
    dist = np.where(goal, 0.0, np.inf)
    if successors is None:
        return dist
    while True:
        new = np.minimum(dist, 1.0 + dist[successors].min(axis=1))
        if np.array_equal(new, dist):
            return dist
        dist = new


def shortest_plan(image: np.ndarray, agent_pos: Sequence[int], agent_dir: int,
                  targets: Sequence[tuple[int, int]], agent) -> list[int] | None:
    """A shortest list of primitive action ids that ends facing one of ``targets``.

    ``image`` is the full symbolic grid (``W x H x 3``, as in observations;
    the agent's own cell may be marked or empty). Returns ``[]`` when the
    agent already faces a target and ``None`` when no plan exists.
    """
    emb = get_embodiment(agent)
    tables = _tables(np.asarray(image), targets, emb)
    height = image.shape[1]
    start = (int(agent_pos[0]) * height + int(agent_pos[1])) * 4 + int(agent_dir)
    h = tables.heuristic
    if h[start] == float("inf"):
        return None
    n_base = len(h)
    start_key = tables.initial_mask * n_base + start
    best = {start_key: 0}
    parent: dict[int, tuple[int, int]] = {}
    frontier = [(h[start], 0, start_key)]
    counter = 0
    n_actions = range(len(tables.actions))
    closed: set[int] = set()
    while frontier:
        _, _, key = heapq.heappop(frontier)
        if key in closed:
            continue
        closed.add(key)
        mask, s = divmod(key, n_base)
        g = best[key]
        if h[s] == 0:
            return _unwind(parent, key, tables.actions)
        successors = []
        for j in n_actions:
            door = tables.door_of[j][s]
            nxt = tables.succ_open[j][s] if door < 0 or (mask >> door) & 1 else tables.succ_closed[j][s]
            if nxt != s:
                successors.append((mask * n_base + nxt, j))
        if tables.toggle_door is not None and tables.toggle_door[s] >= 0:
            successors.append(((mask ^ (1 << tables.toggle_door[s])) * n_base + s, -1))
        for child, j in successors:
            if (child in best and best[child] <= g + 1) or h[child % n_base] == float("inf"):
                continue
            best[child] = g + 1
            parent[child] = (key, j)
            counter += 1
            heapq.heappush(frontier, (g + 1 + h[child % n_base], counter, child))
    return None


def _unwind(parent: dict[int, tuple[int, int]], key: int, actions: list[int]) -> list[int]:
    plan = []
    while key in parent:
        key, j = parent[key]
        plan.append(TOGGLE if j < 0 else actions[j])
    return plan[::-1]


def expert_plan(env) -> list[int] | None:
    """The expert's plan for a reset level (any ucap env exposing ``target_cells``).

    When the agent starts facing the target, BabyAI only reports success after
    a step, so the plan is ``[done]`` (when the agent has ``done``).
    """
    base = env.unwrapped
    plan = shortest_plan(base.full_grid(), base.agent_pos, base.agent_dir,
                         base.target_cells, base.embodiment)
    if plan == [] and DONE in base.embodiment.action_set:
        return [DONE]
    return plan


@dataclass
class ExpertReport:
    """What ``ucap expert`` prints for one agent."""

    episodes: int
    successes: int
    lengths: list[int]
    skipped_short: int
    first_seed: int
    last_seed: int

    def to_dict(self) -> dict:
        return {
            "episodes": self.episodes,
            "success_rate": self.successes / self.episodes if self.episodes else 0.0,
            "mean_length": float(np.mean(self.lengths)) if self.lengths else 0.0,
            "max_length": max(self.lengths, default=0),
            "skipped_short": self.skipped_short,
            "seeds": [self.first_seed, self.last_seed],
        }


def run_expert(level, agent, episodes: int, seed: int = 0, min_length: int = 4,
               progress=None) -> ExpertReport:
    """Run the expert on ``episodes`` layouts (seeds ``seed, seed + 1, ...``) and score it.

    Layouts whose plan is shorter than ``min_length`` actions are skipped (as
    the datasets do), so the report covers exactly ``episodes`` episodes. A
    layout with no plan counts as a failure. ``progress`` is called with 1 per
    finished episode.
    """
    from ucap.world.envs import make_env  # local: the env package imports nothing from here

    env = make_env(level, agent)
    report = ExpertReport(0, 0, [], 0, seed, seed)
    current = seed
    max_attempts = 100 * episodes + 1000
    while report.episodes < episodes:
        if current - seed >= max_attempts:
            raise UcapError(f"only {report.episodes} of {max_attempts} layouts had a plan of at least "
                            f"{min_length} actions; lower --min-length")
        env.reset(seed=current)
        plan = expert_plan(env)
        report.last_seed = current
        current += 1
        if plan is not None and len(plan) < min_length:
            report.skipped_short += 1
            continue
        success = False
        if plan is not None:
            for action in plan:
                _, _, terminated, truncated, info = env.step(action)
                if terminated or truncated:
                    break
            success = info["success"] if plan else False
            report.lengths.append(env.step_count)
        report.episodes += 1
        report.successes += int(success)
        if progress is not None:
            progress(1)
    return report
