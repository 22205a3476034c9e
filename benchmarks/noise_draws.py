"""Noise draws against one draw, at matched CPU-minutes, on validation layouts.

    python benchmarks/noise_draws.py --evaluation STAGES/evaluate-KEY --draws 4 --steps 9500 \\
        --out bench-draws/ [--episodes 32] [--threads 1]

``--evaluation`` is a pipeline's evaluation stage of a planner (e.g. the quick maze's pooled action-space
planner on agents 0-5, from ``ucap reproduce agents --level goto-distractor-large``). Its planner is the
baseline, trained as the pipeline trains it (one noise draw per window). This script retrains it with
``--noise-draws`` (``ucap train planner --noise-draws``) from the same warm start, on the same data, with
every setting counted in steps (the length, warm-up, validations, checkpoints, snapshots) scaled by
``--steps`` over the baseline's steps: choose ``--steps`` so that the run costs the baseline's CPU-minutes
(``benchmarks/roofline.py`` gives the cost of a step either way). Then it evaluates each pair of snapshots
(the i-th of each run) as the stage evaluates (its IVDs, learned dynamics and inference), on the
validation layouts of the stage's agents, and prints each snapshot's steps, CPU-minutes and success.
Validation layouts only: this is a choice of default, never made on test layouts.

Writes ``OUT/draws.json``; the retrained run is ``OUT/draws-K`` (rerun the command to resume it).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

#: The step-counted settings of a run, scaled with its length.
STEP_SETTINGS = ("warmup", "val_every", "ckpt_every")


def scaled_run(baseline: Path, out: Path, draws: int, steps: int):
    """The baseline run's training config with ``draws`` noise draws and ``steps`` steps."""
    from ucap.train.planner import TrainConfig

    train = json.loads((baseline / "config.json").read_text())["train"]
    scale = steps / train["steps"]
    changed = {name: max(1, round(train[name] * scale)) for name in STEP_SETTINGS}
    snapshots = tuple(max(1, round(s * scale)) for s in train["snapshot_steps"]) or (steps,)
    return TrainConfig(**{**train, **changed, "out": str(out), "noise_draws": draws, "steps": steps,
                          "snapshot_steps": snapshots})


def snapshots(run: Path) -> list[Path]:
    return sorted(run.glob("snapshot-step*.pt"), key=lambda p: int(p.stem.removeprefix("snapshot-step")))


def success(stage: dict, planner: Path, episodes: int) -> float:
    """Mean success over the stage's agents on validation layouts, evaluated as the stage evaluates."""
    from ucap.act.methods import build_method
    from ucap.eval.evaluate import evaluate
    from ucap.experiments.jobs import _inference

    config, inputs = stage["config"], stage["inputs"]
    ivds = [path for name, path in sorted(inputs.items()) if name.startswith("ivd:")]
    method = build_method(config["level"], planner=planner, ivd=ivds, inference=_inference(config),
                          dynamics_model=inputs.get("dynamics"))
    report = evaluate(config["level"], config["agents"], method.make, method.name, episodes=episodes, split="val")
    rates = [r["success_rate"] for r in report["results"].values()]
    return sum(rates) / len(rates)


def describe(path: Path, stage: dict, episodes: int) -> dict:
    checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    return {"snapshot": path.name, "step": int(checkpoint["step"]),
            "cpu_minutes": float(checkpoint["cpu_seconds"]) / 60, "val_success": success(stage, path, episodes)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--evaluation", required=True, help="a pipeline's evaluation stage directory of a planner")
    parser.add_argument("--draws", type=int, default=4, help="noise draws per window of the retrained run")
    parser.add_argument("--steps", type=int, required=True, help="steps of the retrained run")
    parser.add_argument("--episodes", type=int, default=32, help="validation episodes per agent and snapshot")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch threads; the pipelines train each stage on cores // workers threads (1 with "
                             "--workers 2 on 2 cores), and CPU-minutes per step grow with threads: match the "
                             "baseline's")
    parser.add_argument("--out", required=True)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    from ucap.train.planner import train_planner

    stage = json.loads((Path(args.evaluation) / "stage.json").read_text())
    model = Path(stage["inputs"]["model"])
    baseline = model / "run" if (model / "run").is_dir() else model
    out = Path(args.out)
    run = out / f"draws-{args.draws}"
    train_planner(scaled_run(baseline, run, args.draws, args.steps), resume=(run / "last.pt").exists())
    rows = {"1 draw": [describe(p, stage, args.episodes) for p in snapshots(baseline)],
            f"{args.draws} draws": [describe(p, stage, args.episodes) for p in snapshots(run)]}
    print(f"validation success, mean over {', '.join(stage['config']['agents'])}, {args.episodes} episodes each")
    for name, snaps in rows.items():
        for row in snaps:
            print(f"  {name:<8} step {row['step']:>6}  {row['cpu_minutes']:6.1f} CPU-min  {row['val_success']:.3f}")
    (out / "draws.json").write_text(json.dumps({"evaluation": args.evaluation, "episodes": args.episodes,
                                                "runs": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
