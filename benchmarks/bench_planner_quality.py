"""Planner quality per CPU-minute: learning curves and success against NFE, efficient vs reference-faithful.

    python benchmarks/bench_planner_quality.py --data DIR/pooled-train.zarr --val-data DIR/pooled-val.zarr \\
        --ivd IVD_DIR --level goto-distractor --minutes 30 --out bench-quality/
    # ablations: the efficient config with one change undone, 10 minutes, two at a time
    python benchmarks/bench_planner_quality.py ... --configs raw-codec,no-film --minutes 10 --snapshots 10 \\
        --episodes 256 --out bench-ablation-1/

The planner configurations train **at the same time, one CPU core each**
(a conservative stand-in for "30 minutes on 2 cores": each gets half the
machine), saving their sampling weights at --snapshots minutes. Then, with
the machine otherwise idle, each snapshot is evaluated with the evaluation
harness (the same validation episodes for all: --split val; choices are never
made on test layouts, --split test is for reporting), and the last one of each config over
an NFE grid of every sampler. The efficient configs plan as `ucap reproduce`'s
demo and quick presets do (--nfe 3 DPM-Solver++, --snap feasible, --execute 1);
the reference config as the paper does (no snapping, 3 actions per plan), with
--reference-nfe DPM-Solver++ for its curve. Finally evaluation speed:
episodes/s of the efficient config at its NFE against the reference configuration (64 Heun
steps = 127 NFE, reference-size network, fp32), on the same episodes.

Prints one table per measurement and writes everything to OUT/quality.json.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

from ucap.act.methods import InferenceConfig
from ucap.core.options import add_options, default_of, explicit

EFFICIENT = ["--preset", "default", "--codec", "field", "--layout", "stacked", "--noise-mean", "0.8", "--film",
             "--text", "bias", "--goal-loss", "0.1"]
CONFIGS = {
    # The efficient configuration (the default of `ucap train planner`).
    "efficient": EFFICIENT,
    # Reference-faithful: raw codes, 3D U-Net with attention everywhere (~6M), Adam 2e-5, no EMA.
    "reference": ["--preset", "reference"],
    # Ablations: the efficient configuration with one change undone.
    "raw-codec": EFFICIENT + ["--codec", "raw"],
    "onehot-codec": EFFICIENT + ["--codec", "onehot"],
    "time-layout": EFFICIENT + ["--layout", "time"],
    "no-film": EFFICIENT + ["--no-film"],
    "edm-noise": EFFICIENT + ["--noise-mean", "-1.2"],
    "text-planes": EFFICIENT + ["--text", "planes"],
    "no-goal-loss": EFFICIENT + ["--goal-loss", "0"],
    "words": EFFICIENT + ["--encoder", "words"],
    "words-planes": EFFICIENT + ["--encoder", "words", "--text", "planes"],
}
#: Training steps per minute at 1 core relative to the efficient config (benchmarks/bench_planner.py), so that
#: each ablation's cosine schedule ends with its time budget as the efficient one's does.
SPEED = {"time-layout": 0.45, "no-goal-loss": 1.16}


def _ucap() -> list[str]:
    return [sys.executable, "-m", "ucap.cli"]


def train_side_by_side(args, out: Path) -> tuple[dict[str, Path], dict[str, float]]:
    """Train the configs at once, one core each; returns their run directories and peak resident MB."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    procs, runs, peak_mb = {}, {}, {}
    for name in args.configs:
        run = out / f"planner-{name}"
        runs[name] = run
        if (run / f"snapshot-{args.snapshots[-1]:g}min.pt").exists():
            continue  # already trained (re-running the benchmark only re-evaluates)
        budget = ["--max-minutes", str(args.minutes), "--snapshot-minutes", ",".join(f"{m:g}" for m in args.snapshots)]
        if args.fixed_steps:  # the steps each config makes in --minutes on an idle core: immune to contention
            budget = []
        cmd = _ucap() + ["train", "planner", "--data", args.data, "--val-data", args.val_data, "--out", str(run),
                         "--conditioning", "action-space", "--steps", str(args.steps.get(name, 1_000_000)),
                         "--device", "cpu", "--quiet", "--val-every", "1000", "--ckpt-every", "1000"] + budget + CONFIGS[name]
        if (run / "last.pt").exists():
            cmd.append("--resume")
        print("$", " ".join(cmd[2:]), flush=True)
        procs[name] = subprocess.Popen(cmd, env=env)
    for name, proc in procs.items():
        _, status, usage = os.wait4(proc.pid, 0)  # wait4: this child's own peak memory
        proc.returncode = os.waitstatus_to_exitcode(status)
        if proc.returncode != 0:
            raise SystemExit(f"training {name} failed")
        peak_mb[name] = usage.ru_maxrss / 1024
        snap = runs[name] / f"snapshot-{args.snapshots[-1]:g}min.pt"
        if args.fixed_steps and not snap.exists():
            shutil.copy(runs[name] / "last.pt", snap)  # the final weights stand for the budget's end
    return runs, peak_mb


def evaluate(planner: Path, args, sampler: str, nfe: int | None, episodes: int, precision: str = "auto",
             snap: str = "none", execute: int = 3) -> dict:
    # --inference reference first: its unset values (nfe, execute) stand for "none" where these are None
    cmd = _ucap() + ["evaluate", "--level", args.level, "--agent", args.agents, "--planner", str(planner),
                     "--ivd", args.ivd, "--inference", "reference", "--sampler", sampler, "--episodes", str(episodes),
                     "--json", "--quiet", "--precision", precision, "--snap", snap, "--execute", str(execute),
                     "--split", args.split]
    if nfe:
        cmd += ["--nfe", str(nfe)]
    started = time.perf_counter()
    report = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)
    seconds = time.perf_counter() - started
    agents = len(report["results"])
    return {"success": report["aggregate"]["mean_success_rate"], "stderr": report["aggregate"]["stderr_over_agents"],
            "per_agent": {a: r["success_rate"] for a, r in report["results"].items()},
            "episodes_per_s": agents * episodes / report["seconds"], "wall_s": seconds}


def inference(name: str, args) -> dict:
    """How a config's plans are sampled and executed: the reference-faithful config plans as the paper does (no
    snapping, 3 actions per plan), with a fast sampler so that its curve is affordable."""
    if name == "reference":
        return {"sampler": args.reference_sampler, "nfe": args.reference_nfe, "snap": "none", "execute": 3}
    given = explicit(args, InferenceConfig)
    return {k: given.get(k, default_of(InferenceConfig, k)) for k in ("sampler", "nfe", "snap", "execute")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True)
    parser.add_argument("--val-data", required=True)
    parser.add_argument("--ivd", required=True)
    parser.add_argument("--level", default="goto-distractor")
    parser.add_argument("--agents", default="standard,no_left,no_right,diagonal,wsad,dir8")
    parser.add_argument("--minutes", type=float, default=30)
    parser.add_argument("--snapshots", default="5,10,20,30")
    parser.add_argument("--configs", default="efficient,reference",
                        help=f"comma list of: {', '.join(CONFIGS)} (all train side by side, one core each)")
    parser.add_argument("--efficient-steps", type=int, default=15000,
                        help="length of the efficient run's cosine schedule for 30 minutes at 1 core "
                             "(scaled to --minutes)")
    parser.add_argument("--episodes", type=int, default=512, help="episodes per agent (efficient config)")
    parser.add_argument("--reference-episodes", type=int, default=32,
                        help="episodes per agent for the reference config (its network is 5x slower)")
    parser.add_argument("--split", choices=("val", "test"), default="val",
                        help="layouts to evaluate on: val (the default: what choices are made on) or test (to report)")
    add_options(parser, InferenceConfig, exclude=("precision", "examples", "device"))  # the efficient configs' inference
    parser.add_argument("--reference-sampler", default="dpmpp_2m")
    parser.add_argument("--reference-nfe", type=int, default=10)
    parser.add_argument("--nfe-grid", default="heun:9,heun:19,heun:39,heun:127,dpmpp_2m:3,dpmpp_2m:5,dpmpp_2m:10,"
                                               "dpmpp_2m:20,euler:5,euler:10")
    parser.add_argument("--reference-nfe-grid", default="dpmpp_2m:5,dpmpp_2m:20",
                        help="the reference network is 5x slower: a shorter grid")
    parser.add_argument("--nfe-episodes", type=int, default=128)
    parser.add_argument("--speed-episodes", type=int, default=16,
                        help="episodes per agent for the speed comparison (127-NFE reference runs are slow; 0 skips it)")
    parser.add_argument("--fixed-steps", action="store_true",
                        help="train each config for the steps it makes in --minutes on an idle core (--efficient-steps "
                             "scaled, times its relative speed) instead of by the clock: for ablations on a busy "
                             "machine; evaluates the final weights only")
    parser.add_argument("--out", required=True)
    args = parser.parse_args()
    args.snapshots = [float(m) for m in args.snapshots.split(",")]
    args.configs = args.configs.split(",")
    args.steps = {name: round(args.efficient_steps * args.minutes / 30 * SPEED.get(name, 1.0))
                  for name in CONFIGS if name != "reference"}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results_path = out / "quality.json"
    results = json.loads(results_path.read_text()) if results_path.exists() else {}

    def save():
        results_path.write_text(json.dumps(results, indent=2))

    runs, peak_mb = train_side_by_side(args, out)
    for name, mb in peak_mb.items():
        results.setdefault(name, {})["train_peak_rss_mb"] = mb
        print(f"  {name:<10} training peak resident memory {mb:.0f} MB")
    for name, run in runs.items():
        log = [json.loads(line) for line in open(run / "log.jsonl")]
        speeds = [r["steps_per_s"] for r in log if "steps_per_s" in r]
        results.setdefault(name, {})["train_steps_per_s_1core"] = speeds[-1] if speeds else None
    save()

    print(f"\nlearning curve: mean success over {args.agents}")
    for name, run in runs.items():
        curve = results[name].setdefault("curve", {})
        for minutes in args.snapshots:
            key = f"{minutes:g}"
            if key not in curve:
                snap = run / f"snapshot-{key}min.pt"
                how = inference(name, args)
                episodes = args.reference_episodes if name == "reference" else args.episodes
                curve[key] = {**evaluate(snap, args, episodes=episodes, **how), **how, "episodes": episodes}
                save()
            r = curve[key]
            print(f"  {name:<10} {key:>4} min  success {r['success']:.3f} ({r['stderr']:.3f})  "
                  f"[{r['sampler']} {r['nfe'] or 127} NFE, snap {r.get('snap', 'none')}, execute "
                  f"{r.get('execute', 3)}, {r['episodes']} episodes]", flush=True)

    print(f"\nsuccess against NFE (last snapshot, {args.nfe_episodes} episodes per agent)")
    last = f"{args.snapshots[-1]:g}"
    for name, run in runs.items():
        grid = results[name].setdefault("nfe", {})
        items = args.nfe_grid if name == "efficient" else args.reference_nfe_grid if name == "reference" else ""
        for item in filter(None, items.split(",")):
            if item not in grid:
                sampler, n = item.split(":")
                episodes = args.nfe_episodes if name == "efficient" else args.reference_episodes // 2
                how = {**inference(name, args), "sampler": sampler, "nfe": int(n)}
                grid[item] = {**evaluate(run / f"snapshot-{last}min.pt", args, episodes=episodes, **how), **how,
                              "episodes": episodes}
                save()
            r = grid[item]
            print(f"  {name:<10} {item:<12} success {r['success']:.3f} ({r['stderr']:.3f})  "
                  f"{r['episodes_per_s']:.2f} episodes/s", flush=True)

    if "efficient" in runs and "reference" in runs and args.speed_episodes > 0:
        fast = evaluate(runs["efficient"] / f"snapshot-{last}min.pt", args, episodes=args.speed_episodes,
                        **inference("efficient", args))
        slow = evaluate(runs["reference"] / f"snapshot-{last}min.pt", args, "heun", None, args.speed_episodes,
                        precision="fp32")
        results["speed"] = {"efficient": fast, "reference": slow, "ratio": fast["episodes_per_s"] / slow["episodes_per_s"]}
        save()
        how = inference("efficient", args)
        print(f"\nevaluation speed ({args.speed_episodes} episodes per agent): efficient {how['sampler']} {how['nfe']} "
              f"NFE (snap {how['snap']}, execute {how['execute']}) {fast['episodes_per_s']:.2f} episodes/s, "
              f"reference heun 127 NFE {slow['episodes_per_s']:.2f} episodes/s: x{results['speed']['ratio']:.1f}")
    print(f"\nwrote {results_path}")


if __name__ == "__main__":
    main()
