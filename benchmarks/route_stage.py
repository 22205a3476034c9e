"""The maze planner's route stage, alone: what each candidate network costs and how well it learns routes.

    python benchmarks/route_stage.py [--steps 1500] [--repeats 5] [--episodes 300] [--configs current,small3]
                                     [--threads 2] [--out route-stage.json]

The route stage (``ucap.models.planner.route.RouteStage``) maps the encoded 19x19 grid and the goal map to
each cell's distance to the instruction's object; the planner's window reads its map around the agent. In
the quick maze preset it costs as many FLOPs as the denoiser. Here each candidate U-Net is trained on its own
(the route loss, the goal given as a sure goal map, as a trained grounding stage draws it) on the standard
agent's training episodes of GoToDistractorLarge, and is measured on validation layouts:

* GFLOP and milliseconds per training step (batch 64, bf16 autocast where the CPU has it, median of
  ``--repeats``), side by side in one process;
* descent accuracy (``ucap.models.planner.route.descent_accuracy``): over every reachable cell, and at the
  agent's cell alone, how often the neighbour the map rates closest is one move nearer the goal.

Validation layouts only: the choice it informs is made without test layouts.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from bench_planner import time_it  # (benchmarks/ is on the path when a benchmark runs)
from roofline import count_flops

from ucap.core.grid import AGENT
from ucap.core.runtime import autocast_dtype
from ucap.models.grounding import PLANNER_HEAT_PEAK
from ucap.models.planner.codec import get_codec
from ucap.models.planner.route import (
    ROUTE_UNET,
    RouteStage,
    descends,
    descent_accuracy,
    route_loss,
    route_targets,
)
from ucap.models.planner.unet import UNetConfig

#: The candidates: the stage before this study (attention at its coarse level), today's (the same, plain
#: convolutions), and cheaper ones (fewer channels at full resolution, one more level).
CONFIGS = {
    "attention": replace(ROUTE_UNET, attention=True, attention_from_level=1),  # the stage before this study
    "plain": ROUTE_UNET,  # the same without attention: today's
    "small3": UNetConfig(channels=8, channel_mult=(1, 2, 4), num_res_blocks=1, heads=2, emb_dim=32, groups=4,
                         attention_from_level=2),
    "small3-noattn": UNetConfig(channels=8, channel_mult=(1, 2, 4), num_res_blocks=1, emb_dim=32, groups=4,
                                attention=False),
    "mid3-noattn": UNetConfig(channels=16, channel_mult=(1, 2, 2), num_res_blocks=1, emb_dim=32, groups=4,
                              attention=False),
}
LEVEL = "goto-distractor-large"


def frames_and_goals(path: Path) -> tuple[np.ndarray, np.ndarray]:
    from ucap.data import open_dataset

    ds = open_dataset(path)
    goals = ds.final_front_cells()
    frames, cells = [], []
    for i in range(ds.num_episodes):
        episode = ds.episode(i)["frames"]
        frames.append(episode)
        cells.append(np.full(len(episode), goals[i]))
    return np.concatenate(frames), np.concatenate(cells)


def inputs(frames: np.ndarray, goals: np.ndarray) -> torch.Tensor:
    """The encoded grid with a sure goal map, as the planner feeds its route stage (without text planes)."""
    cells = get_codec("field").encode_context(frames)
    goal = torch.zeros(len(frames), 1, *cells.shape[-2:])
    goal.view(len(frames), -1)[torch.arange(len(frames)), torch.as_tensor(goals, dtype=torch.long)] = PLANNER_HEAT_PEAK
    return torch.cat([cells, goal], dim=1)


def agent_descent(pred: torch.Tensor, dist: torch.Tensor, frames: np.ndarray) -> float:
    """:func:`descent_accuracy` at the agent's cell alone (where the planner's next step is decided)."""
    asked = torch.from_numpy(frames[..., 0] == AGENT) & (dist > 0)
    return float(descends(pred, dist)[asked].float().mean()) if asked.any() else float("nan")


def study(name: str, config: UNetConfig, train, val, steps: int, repeats: int, amp, seed: int = 0) -> dict:
    torch.manual_seed(seed)
    x_train, d_train, _ = train
    stage = RouteStage(x_train.shape[1], config)
    optimizer = torch.optim.AdamW(stage.parameters(), lr=2e-3, weight_decay=0.0)
    rng = np.random.default_rng(seed)

    def step():
        idx = torch.from_numpy(rng.integers(0, len(x_train), 64))
        with torch.autocast("cpu", dtype=amp, enabled=amp is not None):
            loss = route_loss(stage(x_train[idx]), d_train[idx])
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        return loss

    flops = count_flops(step)
    seconds = time_it(step, repeats, inner=4)
    start = time.process_time()
    for _ in range(steps):
        step()
    cpu_s = time.process_time() - start
    x_val, d_val, f_val = val
    with torch.no_grad(), torch.autocast("cpu", dtype=amp, enabled=amp is not None):
        pred = torch.cat([stage(x_val[i:i + 256]).float() for i in range(0, len(x_val), 256)])
    return {"name": name, "parameters": sum(p.numel() for p in stage.parameters()),
            "gflop_per_step": flops / 1e9, "ms_per_step": seconds * 1e3, "train_cpu_s": cpu_s, "steps": steps,
            "val_descent": descent_accuracy(pred, d_val), "val_descent_at_agent": agent_descent(pred, d_val, f_val),
            "val_loss": float(route_loss(pred, d_val))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=1500, help="training steps per candidate (batch 64)")
    parser.add_argument("--repeats", type=int, default=5, help="timed repeats of 4 steps (median)")
    parser.add_argument("--episodes", type=int, default=300, help="training episodes (standard agent)")
    parser.add_argument("--val-episodes", type=int, default=60)
    parser.add_argument("--configs", default=",".join(CONFIGS), help=f"from {', '.join(CONFIGS)}")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--precision", default="auto", choices=("auto", "fp32", "bf16"),
                        help="autocast as the planner's --precision (auto: bf16 where the CPU has it)")
    parser.add_argument("--out", type=Path, help="also write every figure as JSON")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    from ucap.data import GenerationConfig, generate

    root = Path(tempfile.mkdtemp())
    sets = {}
    for split, episodes in (("train", args.episodes), ("val", args.val_episodes)):
        path = generate(GenerationConfig(LEVEL, "standard", episodes, split=split, block_size=episodes),
                        root / f"{split}.zarr", workers=1)
        frames, goals = frames_and_goals(path)
        if split == "val":
            frames, goals = frames[::4], goals[::4]
        sets[split] = inputs(frames, goals), route_targets(frames, goals), frames
    amp = autocast_dtype(args.precision, torch.device("cpu"))
    print(f"{len(sets['train'][0])} training frames, {len(sets['val'][0])} validation frames, "
          f"{args.steps} steps of batch 64, precision {amp}")
    results = []
    print("| route stage | parameters | GFLOP/step | ms/step | train CPU-s | val descent | at the agent | val loss |")
    print("|---|---|---|---|---|---|---|---|")
    for name in args.configs.split(","):
        r = study(name, CONFIGS[name], sets["train"], sets["val"], args.steps, args.repeats, amp)
        results.append(r)
        print(f"| {name} | {r['parameters']:,} | {r['gflop_per_step']:.2f} | {r['ms_per_step']:.0f} | "
              f"{r['train_cpu_s']:.0f} | {r['val_descent']:.3f} | {r['val_descent_at_agent']:.3f} | "
              f"{r['val_loss']:.4f} |", flush=True)
    if args.out:
        args.out.write_text(json.dumps({"threads": args.threads, "torch": torch.__version__, "results": results},
                                       indent=2))


if __name__ == "__main__":
    main()
