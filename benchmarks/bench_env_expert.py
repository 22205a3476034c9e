"""Environment and expert speed on one core: env steps/s, resets/s, expert episodes/s.

An expert episode = reset + plan + execute the plan (observations included),
the unit of dataset generation. Each figure is the median of --repeats runs.

    python benchmarks/bench_env_expert.py [--repeats 5] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from ucap.core.embodiments import parse_agents  # noqa: E402
from ucap.world.envs import LEVELS, make_env  # noqa: E402
from ucap.world.expert import expert_plan  # noqa: E402


def random_steps_per_s(level: str, steps: int) -> float:
    env = make_env(level, "all")
    env.reset(seed=0)
    actions = np.random.default_rng(0).integers(0, 19, size=steps)
    start = time.perf_counter()
    for i, a in enumerate(actions):
        _, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            env.reset(seed=i)
    return steps / (time.perf_counter() - start)


def resets_per_s(level: str, n: int) -> float:
    env = make_env(level)
    start = time.perf_counter()
    for seed in range(n):
        env.reset(seed=seed)
    return n / (time.perf_counter() - start)


def expert_episodes_per_s(level: str, agent, n: int, seed0: int) -> float:
    env = make_env(level, agent)
    start = time.perf_counter()
    for seed in range(seed0, seed0 + n):
        env.reset(seed=seed)
        for a in expert_plan(env):
            env.step(a)
    return n / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    results = {}
    for level in LEVELS:
        maze = level == "goto-distractor-large"
        n_eps = 100 if maze else 500
        row = {
            "env_steps_per_s": statistics.median(random_steps_per_s(level, 5000) for _ in range(args.repeats)),
            "resets_per_s": statistics.median(resets_per_s(level, n_eps) for _ in range(args.repeats)),
            "expert_episodes_per_s": {},
        }
        for emb in parse_agents("all"):
            runs = [expert_episodes_per_s(level, emb, n_eps, 10_000 * r) for r in range(args.repeats)]
            row["expert_episodes_per_s"][emb.name] = statistics.median(runs)
        row["expert_episodes_per_s_median_over_agents"] = statistics.median(row["expert_episodes_per_s"].values())
        results[level] = row
        if not args.json:
            per_agent = ", ".join(f"{k} {v:.0f}" for k, v in row["expert_episodes_per_s"].items())
            print(f"{level}: {row['env_steps_per_s']:,.0f} env steps/s, {row['resets_per_s']:,.0f} resets/s, "
                  f"expert {row['expert_episodes_per_s_median_over_agents']:.0f} episodes/s "
                  f"(median over agents; {per_agent})")
    if args.json:
        print(json.dumps({"repeats": args.repeats, "results": results}, indent=2))


if __name__ == "__main__":
    main()
