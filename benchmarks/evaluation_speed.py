"""Evaluation speed of the default inference at several NFE, timed side by side in one process.

    python benchmarks/evaluation_speed.py [--planner pretrained:goto-distractor] [--ivd pretrained:goto-distractor]
                                          [--dynamics-model pretrained:goto-distractor] [--level goto-distractor] [--agents 0,1,2,3,4,5] [--episodes 32]
                                          [--nfe 10,1] [--repeats 3] [--split val]

Every NFE evaluates the same validation episodes with the default (``efficient``) inference, learned
dynamics included; the runs alternate (10, 1, 10, 1, ...) so a change in the machine's speed hits both.
It prints, per NFE, the median seconds over repeats, episodes/s and the speed-up over the first NFE. A
distilled planner (``ucap train planner --distill``) always plans at 1 NFE, so its speed is the 1-NFE row.
"""

from __future__ import annotations

import argparse
import statistics
import time

from ucap.act.methods import INFERENCE_PRESETS, build_method
from ucap.core.embodiments import parse_agents
from ucap.eval.evaluate import evaluate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--planner", default="pretrained:goto-distractor")
    parser.add_argument("--ivd", default="pretrained:goto-distractor")
    parser.add_argument("--dynamics-model", default="pretrained:goto-distractor")
    parser.add_argument("--level", default="goto-distractor")
    parser.add_argument("--agents", default="0,1,2,3,4,5")
    parser.add_argument("--episodes", type=int, default=32)
    parser.add_argument("--nfe", default="10,1")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--split", default="val")
    args = parser.parse_args()
    agents = parse_agents(args.agents)
    grid = [int(n) for n in args.nfe.split(",")]
    methods = {nfe: build_method(args.level, planner=args.planner, ivd=args.ivd, dynamics_model=args.dynamics_model,
                                 inference=INFERENCE_PRESETS["efficient"].with_overrides(nfe=nfe)) for nfe in grid}
    seconds, success = {nfe: [] for nfe in grid}, {}
    for _ in range(args.repeats):
        for nfe, method in methods.items():
            start = time.perf_counter()
            report = evaluate(args.level, agents, method.make, method.name, episodes=args.episodes, split=args.split)
            seconds[nfe].append(time.perf_counter() - start)
            success[nfe] = report["aggregate"]["mean_success_rate"]
    episodes = args.episodes * len(agents)
    base = statistics.median(seconds[grid[0]])
    print(f"{args.level}, agents {args.agents}, {args.episodes} {args.split} episodes each, planner {args.planner}, "
          f"median of {args.repeats}")
    for nfe in grid:
        median = statistics.median(seconds[nfe])
        print(f"  {nfe:>3} NFE: {median:6.2f} s, {episodes / median:6.1f} episodes/s (x{base / median:4.2f})  "
              f"success {success[nfe]:.3f}")


if __name__ == "__main__":
    main()
