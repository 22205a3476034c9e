"""Planner speed: training steps/s at batch 64 and network evaluations/s at batch 512.

    python benchmarks/bench_planner.py [--repeats 5] [--configs default:agent:stacked,reference:raw:time] [--grid 8]

Each config is ``network preset:codec:layout`` (ucap.models.planner.model). For each config and precision (fp32, bf16 autocast), it times a full
training step (forward, EDM loss, backward, AdamW) at batch 64 and one
denoiser evaluation at batch 512 (no grad), on synthetic inputs of the right
shapes, after warm-up. Figures are medians over --repeats timed runs;
ratios bf16/fp32 are printed beside them.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from ucap.models.planner.model import (
    PLANNER_PRESETS,
    PlannerConfig,
    agent_condition,
    build_denoiser,
    build_loss,
    count_parameters,
    get_codec,
)


def _inputs(config: PlannerConfig, batch: int) -> tuple[torch.Tensor, dict]:
    grid, codec = config.grid, get_codec(config.codec)
    cond = {"x0": torch.randn(batch, codec.context_channels, *grid), "text": torch.randn(batch, config.text_dim),
            "agent": agent_condition(config, [k % 8 for k in range(batch)])}
    return torch.randn(batch, codec.channels, config.horizon, *grid), cond


def time_it(fn, repeats: int, inner: int) -> float:
    fn()  # warm-up
    runs = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(inner):
            fn()
        runs.append((time.perf_counter() - start) / inner)
    return statistics.median(runs)


def bench(spec: str, grid: int, repeats: int) -> None:
    preset, codec, layout = spec.split(":")
    config = PlannerConfig(grid=(grid, grid), conditioning="action-space", unet=PLANNER_PRESETS[preset].unet,
                           codec=codec, layout=layout)
    denoiser = build_denoiser(config)
    loss_fn = build_loss(config)
    optimizer = torch.optim.AdamW(denoiser.parameters(), lr=1e-4)
    x_train, cond_train = _inputs(config, 64)
    x_eval, cond_eval = _inputs(config, 512)
    sigma = torch.full((512,), 1.0)
    results = {}
    for name, dtype in (("fp32", None), ("bf16", torch.bfloat16)):
        def train_step():
            with torch.autocast("cpu", dtype=dtype or torch.float32, enabled=dtype is not None):
                loss = loss_fn(denoiser, x_train, **cond_train).mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()

        @torch.no_grad()
        def evaluate():
            with torch.autocast("cpu", dtype=dtype or torch.float32, enabled=dtype is not None):
                denoiser(x_eval, sigma, **cond_eval)

        results[name] = (1 / time_it(train_step, repeats, 3), 512 / time_it(evaluate, repeats, 1))
    (t32, e32), (t16, e16) = results["fp32"], results["bf16"]
    print(f"{spec:<24} {count_parameters(denoiser) / 1e6:5.2f}M params, {grid}x{grid}: "
          f"train {t32:5.2f} steps/s fp32, {t16:5.2f} bf16 (x{t16 / t32:.2f}) at batch 64; "
          f"{e32:7.0f} evaluations/s fp32, {e16:7.0f} bf16 (x{e16 / e32:.2f}) at batch 512")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--configs", default="default:agent:stacked,default:raw:time,reference:raw:time")
    parser.add_argument("--grid", type=int, default=8)
    args = parser.parse_args()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    for spec in args.configs.split(","):
        bench(spec, args.grid, args.repeats)


if __name__ == "__main__":
    main()
