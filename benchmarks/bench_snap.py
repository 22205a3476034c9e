"""What snapping a plan costs: milliseconds per plan of each ``--snap`` mode, per level and agent.

    python benchmarks/bench_snap.py [--levels goto-distractor,goto-distractor-large] [--agents all]
                                    [--layouts 20] [--repeats 5]

Each plan is 3 frames from a real layout whose last frame puts the agent on a
random free cell (the hardest case for ``reach``: its search must go far).
Every mode snaps the same plans; the printed figure is the median over
repeats of the mean time per plan, single-threaded.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from ucap.act.snap import SNAPS, snap_plans
from ucap.core.embodiments import parse_agents
from ucap.core.grid import AGENT, EMPTY
from ucap.models.dynamics import TRUE_DYNAMICS
from ucap.world import frames
from ucap.world.envs import make_env


def random_plans(level: str, agent, layouts: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """``(plans (N, 3, X, Y, 3), current grids (N, X, Y, 3))``: per layout, a plan ending on a random free cell."""
    env = make_env(level, agent)
    planned, current = [], []
    for seed in range(layouts):
        obs, _ = env.reset(seed=seed)
        grid = obs["image"]
        free = np.argwhere(grid[..., 0] == EMPTY)
        goal = grid.copy()
        (x, y), = frames.agent_cells(grid)
        goal[x, y] = (EMPTY, 0, 0)
        gx, gy = free[rng.integers(len(free))]
        goal[gx, gy] = (AGENT, 0, rng.integers(4))
        planned.append(np.stack([grid, grid, goal]))
        current.append(grid)
    return np.stack(planned), np.stack(current)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--levels", default="goto-distractor,goto-distractor-large")
    parser.add_argument("--agents", default="all")
    parser.add_argument("--layouts", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    print(f"{'level':24s} {'agent':14s} " + " ".join(f"{m:>10s}" for m in SNAPS) + "   (ms per plan)")
    for level in args.levels.split(","):
        for agent in parse_agents(args.agents):
            planned, current = random_plans(level, agent, args.layouts, rng)
            cells = []
            for name in SNAPS:
                times = []
                for _ in range(args.repeats):
                    start = time.perf_counter()
                    snap_plans(planned, current, name, agent, TRUE_DYNAMICS)
                    times.append((time.perf_counter() - start) / len(planned) * 1000)
                cells.append(statistics.median(times))
            print(f"{level:24s} {agent.name:14s} " + " ".join(f"{c:10.3f}" for c in cells))


if __name__ == "__main__":
    main()
