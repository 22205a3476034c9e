"""Choose inference settings blind: success of each setting on validation embodiments and validation layouts.

    python benchmarks/choose_inference.py --planner RUN [--ivd UNIVERSAL_IVD|IVD,IVD,...] [--dynamics-model DIR]
        [--variants snap=reach;snap=feasible;snap=none,execute=3] [--episodes 64] [--agents validation]
        [--split val] [--out report.json]

The agents are the validation embodiments (:mod:`ucap.experiments.validation`: random action spaces from a
seed stream of their own, none of them a training, held-out or zero-shot agent) unless --agents names
others (``train``: agents 0-5; groups and names, comma-separated); the IVD must label them (a universal IVD),
or a variant labels them with the learned dynamics (``label=auto``: an agent's own IVD where it has one, else
the dynamics; --ivd defaults to the planner's own set where it is ``pretrained:NAME``). Each variant is a ';'-separated list of InferenceConfig
overrides (``field=value,...``) evaluated on the same episodes; the table gives the mean success over the
agents and each agent's. Test agents and test layouts are for reporting, never for choosing: --split test
is refused unless --report is given.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import fields

from ucap.act.methods import InferenceConfig, build_method, get_inference
from ucap.core.embodiments import IN_DISTRIBUTION, get_embodiment, parse_agents
from ucap.eval.evaluate import evaluate
from ucap.experiments.validation import validation_embodiments


def _variant(spec: str) -> dict:
    types = {f.name: f.type for f in fields(InferenceConfig)}
    out = {}
    for item in filter(None, spec.split(",")):
        key, value = item.split("=")
        out[key] = None if value == "none" and key in ("nfe", "execute") else (
            int(value) if "int" in str(types[key]) and value.isdigit() else value)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--planner", required=True)
    parser.add_argument("--ivd", help="a universal IVD (it labels agents without data), or a comma "
                                                     "list of IVDs, one for each of --agents")
    parser.add_argument("--dynamics-model", help="the learned dynamics (default: as `ucap evaluate` finds it)")
    parser.add_argument("--level", default="goto-distractor")
    parser.add_argument("--variants", default="snap=reach;snap=feasible;snap=none,execute=3")
    parser.add_argument("--agents", default="validation", help="'validation' (the validation embodiments) or "
                                                                "agents as --agent names them")
    parser.add_argument("--episodes", type=int, default=64)
    parser.add_argument("--split", choices=("val", "test"), default="val")
    parser.add_argument("--report", action="store_true", help="allow --split test (reporting, not choosing)")
    parser.add_argument("--out", help="write the results as JSON")
    args = parser.parse_args()
    if args.split == "test" and not args.report:
        parser.error("choices are made on validation layouts: --split test needs --report")
    agents = [a for item in args.agents.split(",") for a in (
        validation_embodiments(args.level) if item == "validation" else
        [get_embodiment(n) for n in IN_DISTRIBUTION] if item == "train" else parse_agents(item))]
    names = [a.name for a in agents]
    base = get_inference("efficient", args.level)
    results = []
    for spec in args.variants.split(";"):
        inference = base.with_overrides(**_variant(spec))
        method = build_method(args.level, planner=args.planner, ivd=args.ivd.split(",") if args.ivd else None,
                              dynamics_model=args.dynamics_model, inference=inference)
        start = time.perf_counter()
        report = evaluate(args.level, names, method.make, method.name, episodes=args.episodes, split=args.split)
        per_agent = {a: r["success_rate"] for a, r in report["results"].items()}
        results.append({"variant": spec, "inference": inference.to_dict(), "mean": report["aggregate"][
            "mean_success_rate"], "agents": per_agent, "seconds": time.perf_counter() - start})
        print(f"{spec:<32} mean {results[-1]['mean']:.3f}  " + "  ".join(f"{a} {v:.3f}" for a, v in per_agent.items())
              + f"  ({results[-1]['seconds']:.0f} s)", flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"level": args.level, "split": args.split, "episodes": args.episodes, "planner": args.planner,
                       "ivd": args.ivd, "agents": {a.name: list(a.actions) for a in agents}, "results": results},
                      f, indent=2)


if __name__ == "__main__":
    main()
