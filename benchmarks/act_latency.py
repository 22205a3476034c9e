"""How long the shipped agents take to act, as a user runs them: ``agent.act(obs)`` in a plain gymnasium loop.

    python benchmarks/act_latency.py [--steps 300] [--repeats 3] [--model pretrained:goto-distractor]

One process, every row timed side by side (the rows take turns, ``--repeats`` times):

* per step: the median and p90 milliseconds of one ``act`` call on minigrid's own
  ``BabyAI-GoToLocalS8N3-v0`` through ``FullyObsWrapper`` (episodes run one after
  another, each seeded), acting on 1 torch thread (``load_agent``'s default) and on
  2, for the UCAP agent (the bundle's default inference: 4 candidate plans, the
  grounded one runs), UCAP with one plan (the default before) and the IL policy; the
  ``diagnose, 2 thread`` row is what every call cost before plan diagnostics
  became optional and ``act`` chose its thread count;
* batched: env steps per second of a gymnasium vector env (``make_vec``, sync, 1, 8
  and 64 envs) driven by ``agent.act(batch, done=...)``, env stepping included,
  with torch on 1 thread and on 2.

``--before DIR`` (a copy of an earlier bundle's folder, e.g. ``src/ucap/pretrained/goto-distractor`` of an
earlier commit) adds its UCAP agent, as ``act`` ran then and as it runs now.
"""

from __future__ import annotations

import argparse
import statistics
import time

import gymnasium
import minigrid  # noqa: F401  (registers the BabyAI levels)
import numpy as np
import torch
from minigrid.wrappers import FullyObsWrapper

import ucap
from ucap.act.methods import get_inference

LEVEL = "BabyAI-GoToLocalS8N3-v0"


def agents(model: str, before: str | None = None) -> dict:
    """Row name -> a fresh agent; ``threads`` is torch's while acting on one observation. ``before``: a copy
    of an earlier pretrained set's folder, loaded by path (its planner, IVDs and dynamics)."""
    rows = {}
    for threads in (1, 2):
        rows[f"ucap, {threads} thread"] = lambda t=threads: ucap.load_agent(model, embodiment="standard", threads=t)
        rows[f"il, {threads} thread"] = lambda t=threads: ucap.load_agent(policy=model, embodiment="standard",
                                                                          threads=t)
    # the default before candidate plans: one plan a replanning, snapped to its end pose
    one_plan = get_inference("efficient", "goto-distractor").with_overrides(snap="reach", candidates=1)
    rows["ucap, one plan, 1 thread"] = lambda: ucap.load_agent(model, embodiment="standard", threads=1,
                                                               inference=one_plan)
    # what one act cost before plan diagnostics became optional and act() chose its own thread count
    rows["ucap, diagnose, 2 thread"] = lambda: ucap.load_agent(model, embodiment="standard", diagnose=True,
                                                               threads=2)
    if before:
        def earlier(**settings):
            return ucap.load_agent(f"{before}/planner/best.pt", ivd=f"{before}/ivd", embodiment="standard",
                                   dynamics_model=f"{before}/dynamics", **settings)
        rows["before: ucap, diagnose, 2 thread"] = lambda: earlier(diagnose=True, threads=2)
        rows["before: ucap, 1 thread"] = lambda: earlier(threads=1)
    return rows


def step_times(agent, steps: int, seed: int) -> list[float]:
    """Seconds of each of ``steps`` act calls over consecutive seeded episodes."""
    env = FullyObsWrapper(gymnasium.make(LEVEL))
    times, episode = [], seed
    obs, _ = env.reset(seed=episode)
    agent.reset()
    while len(times) < steps:
        start = time.perf_counter()
        action = agent.act(obs)
        times.append(time.perf_counter() - start)
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            episode += 1
            obs, _ = env.reset(seed=episode)
            agent.reset()
    return times


def batched_rate(agent, num_envs: int, env_steps: int, seed: int) -> float:
    """Env steps per second of a vector env of ``num_envs`` driven by the agent's batched ``act``."""
    envs = gymnasium.make_vec(LEVEL, num_envs=num_envs, vectorization_mode="sync", wrappers=[FullyObsWrapper])
    obs, _ = envs.reset(seed=seed)
    agent.reset()
    done = np.zeros(num_envs, dtype=bool)
    calls = max(1, env_steps // num_envs)
    start = time.perf_counter()
    for _ in range(calls):
        obs, _, terminated, truncated, _ = envs.step(agent.act(obs, done=done))
        done = terminated | truncated
    rate = calls * num_envs / (time.perf_counter() - start)
    envs.close()
    return rate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="pretrained:goto-distractor", help="planner + IVDs + policy set")
    parser.add_argument("--steps", type=int, default=300, help="act calls per row and repeat")
    parser.add_argument("--env-steps", type=int, default=1280, help="env steps per batched row and repeat")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--batched-only", action="store_true")
    parser.add_argument("--profile", action="store_true", help="profile the UCAP agent's act calls on one "
                        "thread (cProfile: where one call's time goes) and stop")
    parser.add_argument("--before", default=None, help="a copy of an earlier pretrained set's folder: its UCAP "
                        "agent timed beside, as act ran then (diagnose, 2 threads) and as it runs now")
    args = parser.parse_args()
    if args.profile:
        return profile(args.model, args.steps)
    made = {name: make() for name, make in agents(args.model, args.before).items()}
    for agent in made.values():  # warm up: first calls build caches and allocate
        step_times(agent, 10, seed=1000)

    if not args.batched_only:
        samples = {name: [] for name in made}
        for repeat in range(args.repeats):
            for name, agent in made.items():
                samples[name] += step_times(agent, args.steps, seed=100 * repeat)
        print(f"act() per step on {LEVEL} (FullyObsWrapper), {args.repeats} x {args.steps} calls per row, ms:")
        print(f"{'agent, torch threads':<34} {'median':>8} {'p90':>8}")
        for name, times in samples.items():
            ms = np.array(times) * 1000
            print(f"{name:<34} {np.median(ms):8.2f} {np.percentile(ms, 90):8.2f}")

    sizes = (1, 8, 64)
    print(f"\nbatched act (make_vec sync, FullyObsWrapper), env steps/s, median of {args.repeats}:")
    print(f"{'agent, torch threads':<26} " + " ".join(f"{f'{n} envs':>8}" for n in sizes))
    for threads in (1, 2):
        torch.set_num_threads(threads)
        for kind in ("ucap", "ucap, one plan", "il"):
            agent = made[f"{kind}, 1 thread"]
            rates = [statistics.median(batched_rate(agent, n, min(args.env_steps, 64 * n), seed=r)
                                       for r in range(args.repeats)) for n in sizes]
            print(f"{f'{kind}, {threads} thread':<26} " + " ".join(f"{r:8.0f}" for r in rates))

def profile(model: str, steps: int) -> None:
    """The UCAP agent's ``steps`` act calls under cProfile: the ucap and torch functions that take the time."""
    import cProfile
    import pstats

    agent = ucap.load_agent(model, embodiment="standard", threads=1)
    step_times(agent, 10, seed=1000)
    profiler = cProfile.Profile()
    profiler.enable()
    times = step_times(agent, steps, seed=0)
    profiler.disable()
    print(f"{steps} act calls, median {1000 * statistics.median(times):.2f} ms (under the profiler); by cumulative time:")
    pstats.Stats(profiler).sort_stats("cumulative").print_stats(r"ucap|torch/nn/modules/module.py", 25)


if __name__ == "__main__":
    main()
