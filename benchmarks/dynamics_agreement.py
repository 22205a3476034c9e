"""Does the learned dynamics snap plans as the true dynamics would? Agreement of the two on real episodes.

    python benchmarks/dynamics_agreement.py --planner pretrained:goto-distractor --ivd pretrained:goto-distractor
        [--dynamics-model DIR] [--agents all] [--episodes 32] [--split test] [--snap reach]

Runs the harness with the default (learned) inference and, at every replanning, also snaps the same sampled
plans with the hand-coded primitive table. Where every chain is the same, the episode is the one the true
dynamics would have run (same actions, same outcome), so the success under both is identical. Prints, per
agent, the success and the share of snapping calls whose chains were identical.
"""

from __future__ import annotations

import argparse

import numpy as np

from ucap.act import methods
from ucap.act.methods import build_method, get_inference
from ucap.core.embodiments import parse_agents
from ucap.eval.evaluate import evaluate
from ucap.models.dynamics import TRUE_DYNAMICS


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--planner", required=True)
    parser.add_argument("--ivd", required=True)
    parser.add_argument("--dynamics-model", help="default: as `ucap evaluate` finds it")
    parser.add_argument("--level", default="goto-distractor")
    parser.add_argument("--agents", default="all")
    parser.add_argument("--episodes", type=int, default=32)
    parser.add_argument("--split", choices=("val", "test"), default="test")
    parser.add_argument("--snap", default="reach")
    args = parser.parse_args()
    inference = get_inference("efficient", args.level).with_overrides(snap=args.snap)
    method = build_method(args.level, planner=args.planner, ivd=args.ivd, dynamics_model=args.dynamics_model,
                          inference=inference)
    counts = {"calls": 0, "same": 0}
    snap = methods.snap_plans

    def both(planned, current, name, embodiment, dynamics):
        learned = snap(planned, current, name, embodiment, dynamics)
        true = snap(planned, current, name, embodiment, TRUE_DYNAMICS)
        counts["calls"] += len(planned)
        counts["same"] += sum(np.array_equal(a, b) for a, b in zip(learned, true))
        return learned

    methods.snap_plans = both
    print(f"{args.level}, {args.split} layouts, {args.episodes} episodes per agent, --snap {args.snap}, "
          f"planner {args.planner}, dynamics {method.config['dynamics_model'] or 'as found'}")
    total = {"calls": 0, "same": 0}
    for agent in parse_agents(args.agents):
        counts.update(calls=0, same=0)
        report = evaluate(args.level, [agent.name], method.make, method.name, episodes=args.episodes,
                          split=args.split)
        total = {k: total[k] + counts[k] for k in total}
        print(f"  {agent.name:<13} success {report['results'][agent.name]['success_rate']:.3f}  "
              f"identical chains {counts['same']}/{counts['calls']}", flush=True)
    print(f"  all agents: identical chains {total['same']}/{total['calls']} "
          f"({total['same'] / max(total['calls'], 1):.4f})")


if __name__ == "__main__":
    main()
