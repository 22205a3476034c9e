"""IL training speed: training transitions/s of `ucap train il`, end to end (data, relabelling, loss, AdamW).

    python benchmarks/bench_il.py --data DATA.zarr [--variant union] [--steps 200] [--repeats 3] [--threads 1,2] \\
        [--configs "32 ch, grounding, colors+types (default);16 ch, grounding, colors+types"]

For each configuration (the old default: 64 channels without grounding stage or
relabelling; 32 channels; + the grounding stage; + colour/type relabelling, the
default; the default at 24 and 16 channels) and each thread count, it trains ``--steps`` steps of a fresh run
(the data loading and every step included, start-up and checkpoints excluded:
the loop's own steps/s) and reports the median over ``--repeats`` runs, in
transitions/s (steps/s x batch size).
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
from pathlib import Path

import torch

from ucap.train.il import ILTrainConfig, train_il

CONFIGS = {
    "64 ch, no grounding, no relabelling (old default)": {"channels": 64, "goal_loss": 0.0, "augment": "none"},
    "32 ch, no grounding, no relabelling": {"channels": 32, "goal_loss": 0.0, "augment": "none"},
    "32 ch, grounding": {"channels": 32, "goal_loss": 0.1, "augment": "none"},
    "32 ch, grounding, colors+types (default)": {},
    # Narrower networks (issue 34: IL at 10,000 transitions/s is above the 32-channel roofline on some CPUs).
    "24 ch, grounding, colors+types": {"channels": 24},
    "16 ch, grounding, colors+types": {"channels": 16},
}


def steps_per_second(data: str, variant: str, agent: str | None, steps: int, settings: dict) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        config = ILTrainConfig(data=data, out=str(Path(tmp) / "run"), variant=variant, agent=agent, steps=steps,
                               val_every=10 * steps, ckpt_every=10 * steps, log_every=steps, verify=False,
                               **settings)
        out = train_il(config, progress=False)
        records = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
        return [r for r in records if "steps_per_s" in r][-1]["steps_per_s"] * config.batch_size


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, help="a training dataset (plain or pooled)")
    parser.add_argument("--variant", default="union", choices=("sa", "union", "heads"))
    parser.add_argument("--agent", default=None, help="the agent of an sa policy")
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", default="1,2", help="comma list of torch thread counts")
    parser.add_argument("--configs", default=";".join(CONFIGS), help="semicolon list of the configurations to time")
    args = parser.parse_args()
    chosen = [c.strip() for c in args.configs.split(";") if c.strip()]
    unknown = [c for c in chosen if c not in CONFIGS]
    if unknown:
        parser.error(f"unknown configuration(s) {unknown}; known: {list(CONFIGS)}")
    print(f"{args.variant} policy, batch 256, {args.steps} steps, median of {args.repeats}; transitions/s")
    for threads in [int(t) for t in args.threads.split(",")]:
        torch.set_num_threads(threads)
        for name in chosen:
            settings = CONFIGS[name]
            runs = [steps_per_second(args.data, args.variant, args.agent, args.steps, settings)
                    for _ in range(args.repeats)]
            print(f"{threads} thread(s) | {name:48s} | {statistics.median(runs):8,.0f} "
                  f"(runs: {', '.join(f'{r:,.0f}' for r in runs)})", flush=True)


if __name__ == "__main__":
    main()
