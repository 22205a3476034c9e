"""How close each training step and evaluation runs to what this machine can do: the roofline benchmark.

    python benchmarks/roofline.py [--repeats 5] [--steps 4] [--parts planner,maze,ivd,il,plan]
                                  [--maze-draws 4] [--threads N] [--out roofline.json]

On real (small, freshly generated) datasets it builds each trainer's own run, at its defaults, through the
same builders ``ucap train`` uses (``planner_run``, ``ivd_run``, ``il_run``), and reports per step:

* FLOPs (``torch.utils.flop_counter``, forward and backward);
* seconds, achieved GFLOP/s, and the fraction of this machine's practical peak: a matmul and the step's
  main convolution (3x3, the U-Net's widest level, its batch and grid), forward and backward, in the
  precision the step uses;
* samples/s;
* a profile breakdown: convolutions, matmuls, normalisation, autocast casts, the optimizer, other
  element-wise operations, and what the profiler does not see (Python, the data loader);
* side by side in the same process, before and after each change that issue 34 made: the per-tensor AdamW,
  clipping and EMA against the fused/foreach step; the fused (flash) attention kernel in bf16 training against
  the plain one; sampling with the conditioning recomputed at every network evaluation against prepared once
  per plan; the maze's route targets searched at every step against cached.

``maze`` times the maze planner twice: at its defaults, and with ``--noise-draws`` (``--maze-draws``): the
same 64 denoiser samples a step from a quarter of the windows, so the route stage over the whole 19x19 grid
runs on 16 of them.

``plan``: one replanning of the evaluation (a batch of 16 agents: the planner's 10-NFE DPM-Solver++ plan of
the efficient planner, 20 in the maze, then the IVD labelling it), untrained weights (the cost does not
depend on them). Every time is the median of ``--repeats`` timed runs after a warm-up; ratios are taken
between runs in the same process, never across invocations.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import json
import statistics
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from bench_planner import time_it  # (benchmarks/ is on the path when a benchmark runs)

from ucap.core.runtime import autocast_dtype
from ucap.train.loop import make_optimizer, optimize, step_seed

CATEGORIES = (
    ("convolution", ("conv", "mkldnn_convolution")),
    ("matmul", ("addmm", "aten::mm", "bmm", "linear", "scaled_dot_product", "matmul", "baddbmm")),
    ("normalisation", ("group_norm", "layer_norm", "batch_norm", "native_group_norm", "native_layer_norm")),
    ("autocast casts", ("aten::to", "_to_copy", "aten::copy_")),
    ("optimizer", ("adamw", "_foreach", "_fused")),
)


def count_flops(fn) -> int:
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops()


def peak(fn, repeats: int) -> float:
    """GFLOP/s of ``fn`` (a kernel of known shape: the practical peak for it)."""
    return count_flops(fn) / time_it(fn, repeats, inner=3) / 1e9


def matmul_peak(amp: torch.dtype | None, repeats: int, n: int = 1024) -> float:
    a, b = torch.randn(n, n), torch.randn(n, n)
    if amp is not None:
        a, b = a.to(amp), b.to(amp)
    return peak(lambda: a @ b, repeats)


def conv_peak(channels: int, grid: tuple[int, int], batch: int, amp: torch.dtype | None, repeats: int) -> float:
    """A 3x3 convolution, forward and backward, at the given width, grid and batch, under ``amp``."""
    conv = torch.nn.Conv2d(channels, channels, 3, padding=1)
    x = torch.randn(batch, channels, *grid, requires_grad=True)

    def step():
        with torch.autocast("cpu", dtype=amp, enabled=amp is not None):
            y = conv(x)
        y.float().sum().backward()

    return peak(step, repeats)


def breakdown(fn, steps: int) -> dict[str, float]:
    """Shares of wall time by operation category (self CPU time of the profiled ops, main thread view);
    ``not in ops`` is wall time the profiler attributes to no operation (Python, data loading)."""
    from torch.profiler import ProfilerActivity, profile

    fn()
    start = time.perf_counter()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(steps):
            fn()
    wall = (time.perf_counter() - start) * 1e6
    shares = {name: 0.0 for name, _ in CATEGORIES} | {"element-wise and other": 0.0}
    for event in prof.key_averages():
        name = event.key.lower()
        category = next((c for c, keys in CATEGORIES if any(k in name for k in keys)), "element-wise and other")
        shares[category] += event.self_cpu_time_total
    profiled = sum(shares.values())
    shares = {k: v / max(wall, profiled) for k, v in shares.items()}
    shares["not in ops"] = max(0.0, 1 - profiled / wall)
    return shares


# --- the runs -----------------------------------------------------------------------------------

def datasets(root: Path) -> dict[str, str]:
    from ucap.data import GenerationConfig, generate, write_mix

    paths = [generate(GenerationConfig("goto-distractor", agent, 96, block_size=48), root / f"{agent}.zarr",
                      workers=1) for agent in ("standard", "wsad")]
    maze = generate(GenerationConfig("goto-distractor-large", "standard", 72, block_size=72), root / "maze.zarr",
                    workers=1)
    return {"pooled": str(write_mix(paths, root / "pooled.zarr")), "standard": str(paths[0]), "maze": str(maze)}


def planner_setup(data: str, out: Path, **settings):
    from ucap.train.planner import TrainConfig, apply_preset, planner_run

    config = apply_preset(TrainConfig(data=data, out=str(out), encoder="hash", device="cpu", **settings),
                          set(settings) | {"device"})
    return config, planner_run(config)[0]


def runs(data: dict[str, str], root: Path, parts: set[str], maze_draws: int = 4):
    """``name -> (config, Run)`` for each trained model asked for."""
    from ucap.train.il import ILTrainConfig, il_run
    from ucap.train.ivd import IVDTrainConfig, ivd_run
    from ucap.core.level_settings import level_settings

    maze = {k: v for k, v in level_settings("goto-distractor-large", "quick")["planner"].items() if k in ("route", "window")}
    made = {}
    if "planner" in parts:
        made["planner 8x8"] = planner_setup(data["pooled"], root / "planner")
    if "maze" in parts:
        made["planner maze"] = planner_setup(data["maze"], root / "maze", **maze)
        if maze_draws > 1:
            made[f"maze, {maze_draws} draws"] = planner_setup(data["maze"], root / "maze-draws", **maze,
                                                               noise_draws=maze_draws)
    if "ivd" in parts:
        for precision in ("fp32", "bf16"):
            config = IVDTrainConfig(data=data["standard"], out=str(root / f"ivd-{precision}"), device="cpu",
                                    precision=precision)
            made[f"ivd {precision}"] = config, ivd_run(config, "standard")[0]
    if "il" in parts:
        config = ILTrainConfig(data=data["pooled"], out=str(root / "il"), encoder="hash", device="cpu")
        made["il-ca-union"] = config, il_run(config)[0]
    return made


def legacy_optimize(model, ema, optimizer, loss, step, config) -> None:
    """The training step before issue 34: per-tensor AdamW, clipping and EMA (Python loops)."""
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if config.grad_clip > 0:
        torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip, foreach=False)
    optimizer.step()
    with torch.no_grad():
        decay = min(config.ema, (1 + step) / (10 + step))
        for p_ema, p in zip(ema.parameters(), model.parameters()):
            p_ema.lerp_(p, 1.0 - decay)
        for b_ema, b in zip(ema.buffers(), model.buffers()):
            b_ema.copy_(b)


def step_function(config, run, legacy: bool = False):
    """One training step of ``run`` as :func:`ucap.train.loop.fit` takes it (a fresh batch each call)."""
    model = run.model
    ema = copy.deepcopy(model).requires_grad_(False)
    optimizer = (torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay,
                                   foreach=False) if legacy else make_optimizer(model, config))
    amp = autocast_dtype(config.precision, torch.device("cpu"))
    batches = run.batches(0)
    counter = iter(range(1 << 30))

    def step():
        k = next(counter)
        batch = next(batches)
        seed = step_seed(config.seed, 0, k)
        rng, gen = np.random.default_rng(seed), torch.Generator().manual_seed(seed)
        with torch.autocast("cpu", dtype=amp, enabled=amp is not None):
            loss = run.loss(model, batch, rng, gen)
        (legacy_optimize if legacy else optimize)(model, ema, optimizer, loss, k, config)

    return step, amp


def time_interleaved(first, second_fn, repeats: int, inner: int, second=contextlib.nullcontext) -> tuple[float, float]:
    """Median seconds per call of ``first`` and of ``second_fn`` (run inside ``second()``), timed in
    alternation so that a change in the machine's load falls on both."""
    times = ([], [])
    for fn, ctx in ((first, contextlib.nullcontext), (second_fn, second)):
        with ctx():
            fn()  # warm-up
    for _ in range(repeats):
        for k, (fn, ctx) in enumerate(((first, contextlib.nullcontext), (second_fn, second))):
            with ctx():
                start = time.perf_counter()
                for _ in range(inner):
                    fn()
                times[k].append((time.perf_counter() - start) / inner)
    return statistics.median(times[0]), statistics.median(times[1])


@contextlib.contextmanager
def fused_attention_everywhere():
    """The planner's attention as before issue 34's kernel choice: PyTorch's fused (flash) kernel in training
    too."""
    from ucap.models.planner import unet

    chosen = unet.attention
    unet.attention = torch.nn.functional.scaled_dot_product_attention
    try:
        yield
    finally:
        unet.attention = chosen


def model_copy(model: torch.nn.Module) -> torch.nn.Module:
    """A copy of ``model`` to train beside it, without the maps of its last forward (graph tensors)."""
    for module in model.modules():
        for name, value in list(vars(module).items()):
            if isinstance(value, torch.Tensor) and value.grad_fn is not None:
                setattr(module, name, None)
    return copy.deepcopy(model)


def widest_conv(model: torch.nn.Module) -> int:
    return max(m.out_channels for m in model.modules() if isinstance(m, torch.nn.Conv2d | torch.nn.Conv3d))


def grid_of(config) -> tuple[int, int]:
    from ucap.data.store import open_dataset

    grid = tuple(open_dataset(config.data).grid)
    window = getattr(config, "window", 0)
    return (window, window) if window else grid


def bench_training(name: str, config, run, repeats: int, steps: int) -> dict:
    step, amp = step_function(config, run)
    flops = count_flops(step)
    seconds = time_it(step, repeats, inner=steps)
    legacy, _ = step_function(config, replace(run, model=model_copy(run.model)), legacy=True)
    legacy_seconds = time_it(legacy, repeats, inner=steps)
    math_seconds, flash_seconds = time_interleaved(step, step, repeats, steps, second=fused_attention_everywhere)
    channels, grid = widest_conv(run.model), grid_of(config)
    peaks = {"matmul": matmul_peak(amp, repeats), "conv3x3": conv_peak(channels, grid, config.batch_size, amp,
                                                                       repeats)}
    achieved = flops / seconds / 1e9
    return {"name": name, "precision": str(amp).replace("torch.", "") if amp else "float32",
            "batch_size": config.batch_size, "gflop_per_step": flops / 1e9, "seconds_per_step": seconds,
            "samples_per_s": config.batch_size / seconds, "gflop_per_s": achieved,
            "peak_gflop_per_s": peaks, "fraction_of_conv_peak": achieved / peaks["conv3x3"],
            "legacy_optimizer_seconds_per_step": legacy_seconds, "fused_speedup": legacy_seconds / seconds,
            "flash_attention_seconds_per_step": flash_seconds, "math_attention_speedup": flash_seconds / math_seconds,
            "breakdown": breakdown(step, steps)}


def bench_route_targets(data: str, repeats: int) -> dict:
    """The maze's route targets for one batch of 64 windows: searched every time, against the cache."""
    from ucap.data.store import open_dataset
    from ucap.models.planner.route import _PASSABLE, _distances, route_targets

    ds = open_dataset(data)
    frames = np.stack([ds.episode(e)["frames"][0] for e in range(min(ds.num_episodes, 64))])
    goals = ds.final_front_cells()[: len(frames)]
    uncached = _distances.__wrapped__

    def search():
        return [uncached(_PASSABLE[g[..., 0]].tobytes(), g.shape[:2], int(c)) for g, c in zip(frames, goals)]

    return {"batch": len(frames), "searched_s": time_it(search, repeats, inner=1),
            "cached_s": time_it(lambda: route_targets(frames, goals), repeats, inner=1)}


def bench_plan(level: str, data: str, repeats: int) -> dict:
    """One replanning of 16 agents: plan (prepared conditioning, then recomputed per evaluation) + IVD."""
    from ucap.act.methods import get_inference
    from ucap.core.embodiments import get_embodiment
    from ucap.data.store import open_dataset
    from ucap.models.planner.conditioning import Conditioner
    from ucap.models.planner.edm import sample
    from ucap.models.planner.model import (
        PLANNER_PRESETS,
        PlannerConfig,
        build_denoiser,
        get_codec,
    )
    from ucap.models.text import MissionTable
    from ucap.train.planner import TrainConfig

    inference = get_inference("efficient", level)
    train = TrainConfig(data=data, out="-")
    maze = level == "goto-distractor-large"
    ds = open_dataset(data)
    missions = list(ds.missions)
    table = MissionTable("hash", missions)
    config = PlannerConfig(grid=tuple(ds.grid), unet=PLANNER_PRESETS[train.preset].unet, text_dim=table.dim,
                           codec=train.codec, layout=train.layout, text=train.text, goal_head=train.goal_loss > 0,
                           action_encoding=train.action_encoding, route="input" if maze else "none",
                           window=9 if maze else 0)
    denoiser = build_denoiser(config).eval()
    conditioner = Conditioner(config, table, {})
    frames = np.stack([ds.episode(e % ds.num_episodes)["frames"][0] for e in range(16)])
    cond = conditioner.inputs(frames, [missions[0]] * 16, [get_embodiment("standard")] * 16, None,
                              torch.device("cpu"))
    codec = get_codec(config.codec)
    size = config.window
    shape = (16, codec.channels, config.horizon, *((size, size) if size else config.grid))
    amp = autocast_dtype("auto", torch.device("cpu"))

    def plan(prepared: bool, grad: bool = False):  # (the FLOP counter's module hooks need grad mode)
        with torch.set_grad_enabled(grad), torch.autocast("cpu", dtype=amp, enabled=amp is not None):
            c = denoiser.net.prepare(**cond) if prepared else cond
            return sample(denoiser, shape, sampler=inference.sampler, nfe=inference.nfe,
                          generator=torch.Generator().manual_seed(0), config=config.edm, **c)

    return {"level": level, "agents": 16, "nfe": inference.nfe,
            "prepared_s": time_it(lambda: plan(True), repeats, inner=1),
            "recomputed_s": time_it(lambda: plan(False), repeats, inner=1),
            "gflop_per_plan": count_flops(lambda: plan(True, grad=True)) / 1e9}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--steps", type=int, default=4, help="training steps per timed run")
    parser.add_argument("--parts", default="planner,maze,ivd,il,plan")
    parser.add_argument("--maze-draws", type=int, default=4, help="noise draws per window of the maze's second "
                        "row (1: no second row)")
    parser.add_argument("--threads", type=int, help="torch threads (default: torch's)")
    parser.add_argument("--out", help="write the report as JSON")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    parts = set(args.parts.split(","))
    report = {"threads": torch.get_num_threads(), "torch": torch.__version__, "training": [], "plans": []}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        data = datasets(root)
        for name, (config, run) in runs(data, root, parts, args.maze_draws).items():
            row = bench_training(name, config, run, args.repeats, args.steps)
            report["training"].append(row)
            print(f"{name:<17} {row['precision']:<8} {row['gflop_per_step']:7.2f} GFLOP/step "
                  f"{row['seconds_per_step'] * 1e3:8.1f} ms/step {row['samples_per_s']:8.0f} samples/s "
                  f"{row['gflop_per_s']:6.1f} GFLOP/s = {row['fraction_of_conv_peak']:.0%} of the conv peak "
                  f"({row['peak_gflop_per_s']['conv3x3']:.0f}; matmul {row['peak_gflop_per_s']['matmul']:.0f}); "
                  f"fused step {row['fused_speedup']:.2f}x the per-tensor one; "
                  f"math attention {row['math_attention_speedup']:.2f}x the flash kernel", flush=True)
            print("    " + ", ".join(f"{k} {v:.0%}" for k, v in row["breakdown"].items()), flush=True)
        if "maze" in parts:
            report["route_targets"] = route = bench_route_targets(data["maze"], args.repeats)
            print(f"route targets, batch {route['batch']}: searched {route['searched_s'] * 1e3:.1f} ms, cached "
                  f"{route['cached_s'] * 1e3:.2f} ms", flush=True)
        if "plan" in parts:
            for level, source in (("goto-distractor", data["pooled"]), ("goto-distractor-large", data["maze"])):
                row = bench_plan(level, source, args.repeats)
                report["plans"].append(row)
                print(f"plan {level:<22} {row['agents']} agents, {row['nfe']} NFE: {row['gflop_per_plan']:.2f} GFLOP,"
                      f" prepared {row['prepared_s'] * 1e3:.0f} ms, recomputed {row['recomputed_s'] * 1e3:.0f} ms "
                      f"({row['recomputed_s'] / row['prepared_s']:.2f}x)", flush=True)
    if args.out:
        Path(args.out).write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
