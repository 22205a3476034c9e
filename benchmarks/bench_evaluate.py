"""Evaluation speed and success: the reference sampler (64 Heun steps = 127 NFE) against few-step samplers.

    python benchmarks/bench_evaluate.py --planner RUN --ivd IVDS [--level goto-distractor]
                                        [--agent standard] [--episodes 512] [--few dpmpp_2m:10,euler:10]

Every configuration runs the same test episodes in the same process, one
after the other, and prints episodes/s, its speed-up over the reference
sampler and the success rate with its standard error.
"""

from __future__ import annotations

import argparse
import time

from ucap.act.methods import INFERENCE_PRESETS, PlanningController, planner_frames
from ucap.act.planner import Planner
from ucap.core.embodiments import parse_agents
from ucap.eval.evaluate import evaluate
from ucap.models.ivd import load_ivds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--planner", required=True)
    parser.add_argument("--ivd", required=True)
    parser.add_argument("--level", default="goto-distractor")
    parser.add_argument("--agent", default="standard")
    parser.add_argument("--episodes", type=int, default=512)
    parser.add_argument("--few", default="dpmpp_2m:10,euler:10", help="sampler:nfe pairs")
    args = parser.parse_args()
    planner, ivds = Planner.load(args.planner), load_ivds(args.ivd)
    agents = parse_agents(args.agent)
    configs = [("heun", 127)] + [(s, int(n)) for s, n in (item.split(":") for item in args.few.split(","))]
    rows = []
    for sampler, nfe in configs:
        inference = INFERENCE_PRESETS["reference"].with_overrides(sampler=sampler, nfe=nfe)  # only the sampler varies
        start = time.perf_counter()
        report = evaluate(args.level, agents, lambda: PlanningController(
            "ucap", planner_frames(planner, inference), ivds, inference), "ucap", episodes=args.episodes)
        seconds = time.perf_counter() - start
        episodes = args.episodes * len(agents)
        success = report["aggregate"]["mean_success_rate"]
        stderr = max(r["stderr"] for r in report["results"].values())
        rows.append((sampler, nfe, episodes / seconds, success, stderr))
    base = rows[0][2]
    print(f"{args.level}, agents {args.agent}, {args.episodes} test episodes each, planner {args.planner}")
    for sampler, nfe, rate, success, stderr in rows:
        print(f"  {sampler:<9} {nfe:>4} NFE/plan: {rate:7.2f} episodes/s (x{rate / base:5.1f})  "
              f"success {success:.3f} (s.e. {stderr:.3f})")


if __name__ == "__main__":
    main()
