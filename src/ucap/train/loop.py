"""What every ucap training loop shares: DDP, checkpointing, logs, schedules, budgets, resume.

The planner, the IVDs and the imitation-learning baselines all train through
these, so they log, checkpoint, resume and fail in the same way: each opens
its run with :func:`open_run` (checks, data, held-out episodes, rank shard,
resume) and trains it with :func:`fit` (under the run directory's lock). A
resumed run must keep every setting that decides its result
(:data:`RESUME_MAY_CHANGE` lists the others).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
import torch.distributed as dist

from ucap.core.errors import UcapError
from ucap.core.locks import check_not_inside, check_output, output_lock, refuse_if_locked
from ucap.core.options import default_of, flag_name, option, validate
from ucap.core.runtime import (
    CHECKPOINT_VERSION,
    DEVICE_HELP,
    PRECISION_HELP,
    PRECISIONS,
    autocast_dtype,
    load_checkpoint,
    read_run_config,
    resolve_device,
    save_checkpoint,
)

if TYPE_CHECKING:
    from ucap.data.store import Dataset


#: Learning-rate schedules after warm-up (:func:`lr_factor`).
SCHEDULES = ("cosine", "constant")


@dataclass
class Dist:
    rank: int = 0
    world: int = 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device: torch.device) -> Dist:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return Dist(dist.get_rank(), dist.get_world_size())


def lr_factor(step: int, steps: int, warmup: int, schedule: str) -> float:
    """Linear warm-up, then cosine decay to 5% (or constant)."""
    if warmup and step < warmup:
        return (step + 1) / warmup
    if schedule == "cosine":
        progress = (step - warmup) / max(1, steps - warmup)
        return 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))
    return 1.0


class Logger:
    """JSONL and TensorBoard logs (rank 0 only) from step ``start`` on: what an earlier call logged after
    the checkpoint being resumed is dropped, so no step is logged twice."""

    def __init__(self, out: Path, enabled: bool, start: int = 0):
        self.enabled, self.jsonl, self.tb = enabled, None, None
        if not enabled:
            return
        _truncate_log(out / "log.jsonl", start)
        self.jsonl = open(out / "log.jsonl", "a")
        try:
            from torch.utils.tensorboard import SummaryWriter
            self.tb = SummaryWriter(str(out / "tb"), purge_step=start + 1)
        except ImportError:  # tensorboard not installed: JSONL only
            self.tb = None

    def log(self, record: dict) -> None:
        if not self.enabled:
            return
        self.jsonl.write(json.dumps(record) + "\n")
        self.jsonl.flush()
        if self.tb is not None:
            for key, value in record.items():
                if key != "step":
                    self.tb.add_scalar(key, value, record["step"])

    def close(self) -> None:
        if self.jsonl:
            self.jsonl.close()
        if self.tb is not None:
            self.tb.close()


def _truncate_log(path: Path, step: int) -> None:
    """Keep the log lines up to ``step`` (a line cut off by a kill is dropped too)."""
    if not path.exists():
        return
    kept = []
    for line in path.read_text().splitlines():
        try:
            record = json.loads(line)
        except ValueError:
            continue
        if isinstance(record, dict) and record.get("step", 0) <= step:
            kept.append(line + "\n")
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(kept))
    os.replace(tmp, path)


#: What ``--out`` of every training command accepts (:func:`check_run_dir`).
RUN_DIR_HELP = ("run directory: new or empty; a run of the same kind only with --resume (ucap never writes into "
                "a directory holding other files, a kept model or --data)")


def check_run_dir(out: Path, kind: str, resume: bool) -> None:
    """A run writes only into a directory that is new, empty, or its own kind's run and ``resume`` asks to
    continue it: never into the user's files, a kept model (``best.pt`` without ``last.pt``) or another run."""
    if not out.is_dir() or not any(out.iterdir()):
        return
    if (out / "last.pt").exists():
        if not resume:
            raise UcapError(f"{out} already holds a run; use --resume to continue it or choose another --out")
        read_run_config(out)
        return  # load_checkpoint checks that last.pt is a run of this kind
    if (out / "best.pt").exists():
        raise UcapError(f"{out} holds a kept model (best.pt, no last.pt to resume from); ucap never writes over "
                        "it: choose another --out")
    try:
        started = read_run_config(out).get("format") == kind
    except UcapError:
        started = False
    if not started:
        raise UcapError(f"{out} is not empty and holds no {kind} run; ucap never writes into other files: "
                        "choose a new or empty directory for --out")
    if not resume:
        raise UcapError(f"{out} holds a run stopped before its first checkpoint; use --resume to start it again "
                        "or choose another --out")


def _write_run_config(out: Path, record: dict, start: int) -> None:
    """``config.json``: the settings the run started with; a resumed run (``start`` > 0) keeps them and
    appends the settings it changed, so the file never claims the whole run used the new ones."""
    path, record = out / "config.json", json.loads(json.dumps(record, default=str))
    if start and path.exists():
        saved = read_run_config(out)
        if isinstance(saved.get("train"), dict):
            changed = {k: v for k, v in record["train"].items() if saved["train"].get(k) != v}
            saved.setdefault("resumed", []).append({
                "step": start, "train": changed, **{k: record[k] for k in ("world_size", "precision", "device")}})
            record = saved
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(record, indent=2))
    os.replace(tmp, path)


# --- the loop -------------------------------------------------------------------------------

#: The largest batch: past it the windows of one step alone outgrow a machine's memory.
MAX_BATCH = 1 << 16


@dataclass(kw_only=True)
class LoopConfig:
    """The fields :func:`fit` reads; each trainer's config extends it and sets its own defaults."""

    steps: int = option(2000, "total optimisation steps of the run (--resume continues to this step)", minimum=1)
    batch_size: int = option(64, "samples per optimisation step", minimum=1, maximum=MAX_BATCH)
    lr: float = option(1e-3, "peak learning rate (AdamW)", above=0)
    warmup: int = option(100, "steps of linear learning-rate warm-up", minimum=0)
    schedule: str = option("cosine", "learning-rate schedule after warm-up: cosine decay to 5%, or constant",
                           choices=SCHEDULES)
    weight_decay: float = option(0.0, "AdamW weight decay", minimum=0)
    ema: float = option(0.0, "EMA decay of the evaluation weights (0 = no EMA)", minimum=0, below=1)
    grad_clip: float = option(1.0, "gradient norm clip (0 = off)", minimum=0)
    precision: str = option("auto", PRECISION_HELP, choices=PRECISIONS)
    seed: int = option(0, "seed of the initial weights, data order and noise", minimum=0)
    log_every: int = option(25, "steps between log lines", minimum=1)
    val_every: int = option(250, "steps between validations", minimum=1)
    ckpt_every: int = option(250, "steps between checkpoints", minimum=1)
    device: str = option("auto", DEVICE_HELP)
    check_replicas: bool = option(False, "each process writes a digest of its final weights (checks that DDP "
                                         "replicas agree)")
    max_minutes: float | None = option(None, "stop (with a checkpoint) after this many minutes of training in "
                                             "this call (each --resume call counts its own minutes)", above=0)
    snapshot_minutes: tuple[float, ...] = option(
        (), "comma list of training minutes at which to also save the sampling weights as "
            "OUT/snapshot-<m>min.pt (learning curves), e.g. 5,10,20,30; a run that finishes earlier writes the "
            "rest with its final weights", minimum=0)
    snapshot_steps: tuple[int, ...] = option(
        (), "comma list of steps at which to also save the sampling weights as OUT/snapshot-step<k>.pt, with "
            "the CPU time spent so far (learning curves against CPU-minutes that do not depend on timing)",
        minimum=1)
    verify: bool = option(True, "recompute the datasets' checksums once before training (--no-verify skips it)")
    patience: int | None = option(None, "stop once the validation loss has not improved for this many "
                                        "validations in a row (a plateau: the run is finished; none: every step)",
                                  minimum=1)
    focus: str | None = option(None, "an agent whose episodes make up every batch but its --replay-fraction, which "
                                     "replays the other agents of the data (finetuning with replay)")
    replay_fraction: float = option(0.5, "with --focus: the share of each batch replayed from the other agents' "
                                         "episodes", above=0, below=1)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class Run:
    """What a model-specific trainer hands to :func:`fit`.

    ``loss(model, batch, rng, generator)`` returns the scalar training loss;
    ``batches(start_step)`` yields the batch stream from that step on (the
    same stream whether or not the run was resumed); ``validate(model, amp)``
    scores the sampling (EMA) weights and returns metrics, one of which,
    ``best``, decides which weights ``best.pt`` keeps (lower is better).
    ``meta`` is stored in every checkpoint (configs, vocabularies...).
    """

    kind: str
    out: Path
    model: torch.nn.Module
    loss: object
    batches: object
    meta: dict
    validate: object = None
    best: str = "val_loss"
    desc: str = "train"


def rank_and_world() -> tuple[int, int]:
    """This process's rank and the world size under torchrun (``0, 1`` otherwise), before any init."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    return (int(os.environ.get("RANK", "0")), world) if world > 1 else (0, 1)


def step_seed(seed: int, rank: int, step: int) -> int:
    """All randomness of one step comes from ``(seed, rank, step)``: resuming replays it exactly."""
    return (seed * 1_000_003 + rank * 7_919 + step) % (2 ** 63)


def fit(run: Run, config: LoopConfig, state: dict | None = None, progress: bool = True, stop_at: int | None = None) -> Path:
    """The shared training loop: AdamW with warm-up and schedule, autocast, clipping, EMA,
    logging, validation, atomic checkpoints, resume, DDP and a NaN guard.

    ``config`` is a :class:`LoopConfig`; ``state`` is the ``last.pt`` payload to resume from. The
    run directory's lock is held throughout (rank 0 writes it); a call that fails before the run's
    first checkpoint removes the directory it created, so no half-run without ``last.pt`` is left.
    """
    if rank_and_world()[0] != 0:
        return _train(run, config, state, progress, stop_at)
    out = run.out
    with output_lock(out):
        if state is None and (out / "last.pt").exists():
            raise UcapError(f"{out} already holds a run (another process wrote it meanwhile); use --resume to "
                            "continue it or choose another --out")
        if state is None:  # again under the lock: another process may have written into it meanwhile
            check_run_dir(out, run.kind, resume=True)
        created = not out.exists()
        try:
            return _train(run, config, state, progress, stop_at)
        except BaseException:
            if created and not (out / "last.pt").exists():
                shutil.rmtree(out, ignore_errors=True)
            raise


def _train(run: Run, config: LoopConfig, state: dict | None, progress: bool, stop_at: int | None) -> Path:
    """:func:`fit`'s loop."""
    import copy
    import hashlib
    import time

    from tqdm import tqdm

    device = resolve_device(config.device)
    ddp = init_distributed(device)
    model = run.model.to(device)
    ema = copy.deepcopy(model).requires_grad_(False)
    optimizer = make_optimizer(model, config)
    start, best, cpu_before = 0, float("inf"), 0.0
    if state is not None:
        model.load_state_dict(state["model"])
        ema.load_state_dict(state["ema"])
        load_optimizer(optimizer, state["optimizer"])
        start, best = int(state["step"]), float(state["best"])
        cpu_before = float(state.get("cpu_seconds", 0.0))
    stale = int(state.get("stale", 0)) if state is not None else 0  # validations since the best one
    best_validated = best
    cpu_started = time.process_time()

    def cpu_seconds() -> float:
        """CPU time of this process (every thread) spent on the run, over all its calls: its budget."""
        return cpu_before + time.process_time() - cpu_started

    trained = torch.nn.parallel.DistributedDataParallel(model) if ddp.world > 1 else model
    amp = autocast_dtype(config.precision, device)
    out = run.out
    if ddp.main:
        out.mkdir(parents=True, exist_ok=True)
        _write_run_config(out, {
            "format": run.kind, **{k: v for k, v in run.meta.items() if isinstance(v, (str, int, float, dict, list))},
            "train": config.to_dict(), "parameters": sum(p.numel() for p in model.parameters()),
            "world_size": ddp.world, "precision": str(amp).replace("torch.", "") if amp else "float32",
            "device": str(device)}, start)
    logger = Logger(out, enabled=ddp.main, start=start)
    end = config.steps if stop_at is None else min(stop_at, config.steps)
    plateau = bool(state is not None and state.get("plateau"))
    if plateau:  # stopped at a plateau: finished, whatever --steps says now
        end = start
    bar = tqdm(total=config.steps, initial=start, desc=run.desc, unit="step", dynamic_ncols=True,
               disable=not (progress and ddp.main), mininterval=1.0)

    def checkpoint(step: int, metrics: dict | None) -> None:
        nonlocal best
        if not ddp.main:
            return
        meta = {"format": run.kind, "version": CHECKPOINT_VERSION, **run.meta, "step": step,
                "cpu_seconds": cpu_seconds()}
        score = metrics.get(run.best) if metrics else None
        improved = score is not None and score <= best
        if improved:
            best = score
        save_checkpoint(out / "last.pt", {**meta, "model": model.state_dict(), "ema": ema.state_dict(),
                                          "optimizer": optimizer.state_dict(), "best": best, "stale": stale,
                                          "plateau": plateau})
        if improved or not (out / "best.pt").exists():
            save_checkpoint(out / "best.pt", {**meta, "ema": ema.state_dict(), "metrics": metrics or {}})

    batches = run.batches(start)
    started, losses, shown = time.perf_counter(), [], {}  # shown: the bar's figures, as last logged
    snapshots = sorted(config.snapshot_minutes)
    step_snapshots = {k for k in config.snapshot_steps if k > start}
    for step in range(start, end):
        batch = next(batches)
        seed = step_seed(config.seed, ddp.rank, step)
        rng, gen = np.random.default_rng(seed), torch.Generator(device=device).manual_seed(seed)
        for group in optimizer.param_groups:
            group["lr"] = config.lr * lr_factor(step, config.steps, config.warmup, config.schedule)
        with torch.autocast(device.type, dtype=amp, enabled=amp is not None):
            loss = run.loss(trained, batch, rng, gen)
        if not torch.isfinite(loss):
            raise UcapError(f"the training loss became {loss.item()} at step {step}; stopping without "
                            "writing a checkpoint (lower --lr?)")
        optimize(model, ema, optimizer, loss, step, config)
        losses.append(loss.item())
        done = step + 1
        bar.update(1)
        if done % config.log_every == 0 or done == config.steps:
            record = {"step": done, "loss": float(np.mean(losses)), "lr": optimizer.param_groups[0]["lr"],
                      "steps_per_s": (done - start) / (time.perf_counter() - started), "cpu_s": cpu_seconds()}
            shown["loss"] = f"{record['loss']:.4f}"
            bar.set_postfix(shown, refresh=False)
            logger.log(record)
            losses = []
        metrics = None
        if run.validate is not None and ddp.main and (done % config.val_every == 0 or done == config.steps):
            metrics = run.validate(ema, amp)
            logger.log({"step": done, **metrics})
            shown.update({k: f"{v:.4f}" for k, v in metrics.items()})
            bar.set_postfix(shown, refresh=False)
            score = metrics.get(run.best)
            if score is not None and score <= best_validated:
                best_validated, stale = score, 0
            else:
                stale += 1
            plateau = config.patience is not None and stale >= config.patience
        minutes = (time.perf_counter() - started) / 60
        out_of_time = config.max_minutes is not None and minutes >= config.max_minutes
        if ddp.world > 1 and (config.max_minutes is not None or config.patience is not None):
            flags = torch.tensor([float(out_of_time), float(plateau)], device=device)  # every rank stops at once
            dist.all_reduce(flags, op=dist.ReduceOp.MAX)
            out_of_time, plateau = bool(flags[0].item()), bool(flags[1].item())
        finished = done == config.steps or plateau  # a finished run is its own snapshot for every later time
        while snapshots and (minutes >= snapshots[0] or finished) and ddp.main:
            save_checkpoint(out / f"snapshot-{snapshots[0]:g}min.pt", {
                "format": run.kind, "version": CHECKPOINT_VERSION, **run.meta, "step": done,
                "minutes": minutes, "ema": ema.state_dict(), "metrics": metrics or {}})
            snapshots.pop(0)
        for k in sorted(k for k in step_snapshots if k <= done or finished):
            if ddp.main:
                save_checkpoint(out / f"snapshot-step{k}.pt", {
                    "format": run.kind, "version": CHECKPOINT_VERSION, **run.meta, "step": done,
                    "cpu_seconds": cpu_seconds(), "ema": ema.state_dict(), "metrics": metrics or {}})
            step_snapshots.discard(k)
        if done % config.ckpt_every == 0 or done == end or out_of_time or plateau:
            checkpoint(done, metrics)
            if ddp.world > 1:
                dist.barrier()
        if out_of_time or plateau:
            break
    bar.close()
    logger.close()
    if config.check_replicas:  # parameters (what DDP keeps equal; batch-norm statistics stay per process)
        digest = hashlib.sha256(b"".join(t.detach().cpu().numpy().tobytes() for t in model.parameters()))
        (out / f"replica-{ddp.rank}.sha256").write_text(digest.hexdigest())
    if ddp.world > 1:
        dist.barrier()
    return out


def make_optimizer(model: torch.nn.Module, config: LoopConfig) -> torch.optim.AdamW:
    """AdamW updating every parameter in one fused kernel (torch's CPU default loops over the tensors in
    Python); ``foreach`` on a torch without a fused CPU AdamW (before 2.4)."""
    settings = {"lr": config.lr, "weight_decay": config.weight_decay}
    try:
        return torch.optim.AdamW(model.parameters(), fused=True, **settings)
    except RuntimeError:
        return torch.optim.AdamW(model.parameters(), foreach=True, **settings)


def load_optimizer(optimizer: torch.optim.Optimizer, saved: dict) -> None:
    """Load a saved optimizer state but keep this optimizer's implementation (``load_state_dict`` would
    bring back the saved run's, e.g. the per-tensor loop of a checkpoint from before :func:`make_optimizer`)."""
    implementation = {k: optimizer.param_groups[0][k] for k in ("fused", "foreach")}
    optimizer.load_state_dict(saved)
    for group in optimizer.param_groups:
        group.update(implementation)


def optimize(model: torch.nn.Module, ema: torch.nn.Module, optimizer: torch.optim.Optimizer, loss: torch.Tensor,
             step: int, config: LoopConfig) -> None:
    """One optimisation step from ``loss``: backward, gradient clipping, AdamW and the EMA of the weights,
    each over all tensors at once."""
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if config.grad_clip > 0:
        torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip, foreach=True)
    optimizer.step()
    decay = min(config.ema, (1 + step) / (10 + step))  # EMA warm-up: early weights fade fast
    update_ema(ema, model, 1.0 - decay)


@torch.no_grad()
def update_ema(ema: torch.nn.Module, model: torch.nn.Module, weight: float) -> None:
    """``ema``'s parameters move ``weight`` of the way to ``model``'s; its buffers (e.g. batch-norm
    statistics) are copied."""
    torch._foreach_lerp_(list(ema.parameters()), list(model.parameters()), weight)
    buffers = list(ema.buffers())
    if buffers:
        torch._foreach_copy_(buffers, list(model.buffers()))


def resumable_batches(make_loader, start_step: int):
    """Endless batches from ``make_loader(epoch)``, starting at global batch ``start_step``.

    Each epoch's order depends only on its number, so batch ``k`` of the
    stream is the same whether or not the run was interrupted and resumed.
    """
    per_epoch = len(make_loader(0))
    if per_epoch == 0:
        raise UcapError("the dataset has fewer samples than one batch; lower --batch-size")
    epoch, skip = divmod(start_step, per_epoch)
    while True:
        for k, batch in enumerate(make_loader(epoch)):
            if k >= skip:
                yield batch
        epoch, skip = epoch + 1, 0


# --- opening a run: its data, its episodes, its directory --------------------------------------

@dataclass
class TrainingData:
    """What :func:`open_run` hands a trainer."""

    out: Path
    data: Dataset
    episodes: np.ndarray       # this rank's training episodes of ``data``
    val: Dataset               # ``data`` itself when episodes were held out
    val_episodes: np.ndarray   # the episodes of ``val`` to validate on
    agents: list[int]          # the ids of the agents trained on
    focus: np.ndarray | None = None  # of ``episodes``, those of the ``focus`` agent (None: no focus)
    replay_fraction: float = 0.5  # with a focus agent: the share of each batch from the other agents
    rank: int = 0              # this process under torchrun (part of its data order seed)
    state: dict | None = None  # ``last.pt`` of the run being resumed
    meta: dict | None = None   # what every checkpoint records of the data: level, grid, content hashes, agents

    def loader(self, batch_size: int, seed, **options):
        """One epoch's training windows (:class:`WindowLoader` ``options``): of every training episode,
        or, with a focus agent, batches of its episodes but for :attr:`replay_fraction` of the others'."""
        from ucap.data.windows import FocusLoader, WindowLoader

        if self.focus is None:
            return WindowLoader(self.data, batch_size=batch_size, episodes=self.episodes, seed=seed, **options)
        others = np.setdiff1d(self.episodes, self.focus)
        return FocusLoader(self.data, batch_size, self.focus, others, 1 - self.replay_fraction, seed, **options)

    @property
    def missions(self) -> list[str]:
        """Every instruction of the training and validation data, sorted."""
        return sorted(set(self.data.missions) | set(self.val.missions))


#: Datasets opened inside :func:`datasets_opened_once`, by resolved path (None: outside it, every call opens).
_OPENED: dict | None = None


@contextlib.contextmanager
def datasets_opened_once():
    """Inside the block, :func:`open_training_dataset` opens each path once and hands the same read-only dataset
    to every run: ``ucap train ivd --agent all`` opened (and checked) the pooled data and each of its sources
    once per agent."""
    global _OPENED
    outer = _OPENED
    _OPENED = {} if outer is None else outer
    try:
        yield
    finally:
        _OPENED = outer


def open_training_dataset(path) -> "Dataset":
    """:func:`ucap.data.store.open_dataset`, once per path inside :func:`datasets_opened_once`."""
    from ucap.data.store import open_dataset

    if _OPENED is None:
        return open_dataset(path)
    key = Path(path).resolve()
    if key not in _OPENED:
        _OPENED[key] = open_dataset(path)
    return _OPENED[key]


def open_run(config, kind: str, agents=None, resume: bool = False, same: dict | None = None,
             defaults: dict | None = None) -> TrainingData:
    """Open a run of checkpoint ``kind`` for ``config`` (its ``data``, ``val_data`` and ``out``).

    First, before any long work: ``config``'s bounds and choices
    (:func:`ucap.core.options.validate`, so library calls are checked as the CLI
    is), its device, that ``out`` can be written and that no other process
    is writing it; then, unless ``config.verify`` is off, the checksums of
    every dataset it reads, once.

    Training episodes are those of ``agents`` (ids or names; default: every
    agent of the data), and validation episodes those of the same agents in
    ``val_data``, which must be of the same level and grid. Without
    ``val_data``, every 20th of the selected episodes (the 1st, 21st, ...) is
    held out for validation instead, the same rule for every trainer, so that
    every run has a validation score to pick ``best.pt`` by. Under torchrun
    each rank then trains on its own shard of the rest (``[rank::world]``).

    ``out`` holding a run is an error unless ``resume``; then its ``last.pt``
    is loaded and must go on as it started (:func:`check_resumed`): ``same``
    holds what the trainer records outside its config (key -> requested
    value, compared with the checkpoint's own), ``defaults`` the settings of
    runs saved before an option existed.
    """
    from ucap.core.embodiments import get_embodiment
    from ucap.data.store import check_training_split, shared_layouts  # here: the CLI imports this
    # module at start-up

    validate(config)
    resolve_device(config.device)
    out, (rank, world) = Path(config.out), rank_and_world()
    check_output(out, directory=True)
    check_not_inside(out, {"--data": config.data, "--val-data": getattr(config, "val_data", None)})
    if rank == 0:  # the process that writes the run and holds its lock (the others may already see it)
        refuse_if_locked(out)
        check_run_dir(out, kind, resume)
    data = open_training_dataset(config.data)
    val = open_training_dataset(config.val_data) if config.val_data else None
    if val is not None and val.level != data.level:
        raise UcapError(f"validation data is from {val.level}, training data from {data.level}")
    if val is not None and tuple(val.grid) != tuple(data.grid):
        raise UcapError(f"validation data has {tuple(val.grid)} grids, training data {tuple(data.grid)}")
    if val is not None and val.observation != data.observation:
        raise UcapError(f"validation data is {val.observation} observations, training data {data.observation}")
    check_training_split(data, "--data")
    if val is not None:
        check_training_split(val, "--val-data")
        if shared := shared_layouts([data], val):
            raise UcapError(f"--val-data {config.val_data} shares {shared} layouts with --data; validate on "
                            "--split val data (or on none: every 20th episode is then held out)")
    if config.verify:
        problems = data.verify() + (val.verify() if val is not None else [])
        if problems:
            raise UcapError(f"{'; '.join(problems)}: the dataset is corrupted; regenerate it (or train on it "
                            "anyway with --no-verify)")
    if agents is None:
        ids, whose = sorted(set(data.agents.tolist())), "the training agents"
    else:
        embodiments = [get_embodiment(a) for a in agents]
        ids, whose = [e.id for e in embodiments], "agent " + ", ".join(repr(e.name) for e in embodiments)
    selected = np.flatnonzero(np.isin(data.agents, ids))
    if not len(selected):
        raise UcapError(f"the dataset has no episodes of {whose}")
    held_out = val is None
    if held_out:
        val, val_episodes = data, selected[::20]
        selected = np.setdiff1d(selected, val_episodes)
    else:
        val_episodes = np.flatnonzero(np.isin(val.agents, ids))
        if not len(val_episodes):
            raise UcapError(f"the validation dataset has no episodes of {whose}")
    meta = {"data_hash": data.content_hash, "val_data_hash": None if held_out else val.content_hash,
            "level": data.level, "grid": list(data.grid),
            "embodiments": [get_embodiment(i).to_dict() for i in ids]}  # registered again on load

    state = None
    if (out / "last.pt").exists():
        if not resume:
            raise UcapError(f"{out} already holds a run; use --resume to continue it or choose another --out")
        state = load_checkpoint(out / "last.pt", kind)
        if config.steps < state["step"]:
            raise UcapError(f"--resume: the run in {out} is at step {state['step']}, past --steps {config.steps}")
        check_resumed(state, out, config, {**meta, **(same or {})}, defaults)
    episodes, focus = selected[rank::world], None
    if config.focus is not None:
        focus_id = get_embodiment(config.focus).id
        focus = episodes[data.agents[episodes] == focus_id]
        if not len(focus) or len(focus) == len(episodes):
            raise UcapError(f"--focus {config.focus}: the training data needs episodes of that agent and of "
                            "others (replay)")
    return TrainingData(out=out, data=data, episodes=episodes, val=val, val_episodes=val_episodes,
                        agents=ids, focus=focus, replay_fraction=config.replay_fraction, rank=rank, state=state,
                        meta=meta)


#: The settings a resumed run may change, because they change neither the weights it trains nor the
#: score that picks ``best.pt``: its length (``steps`` extends it), time budgets, how often it logs,
#: validates and checkpoints, where it runs and what it checks. Every other field of a run's config,
#: ``data``, ``lr`` and ``precision`` included, must be as the run started.
RESUME_MAY_CHANGE = frozenset({"out", "steps", "max_minutes", "snapshot_minutes", "snapshot_steps", "log_every",
                               "val_every", "ckpt_every", "device", "check_replicas", "verify"})


def check_resumed(state: dict, out: Path, config, same: dict, defaults: dict | None = None) -> None:
    """A resumed run must go on as it started: every field of ``config`` outside
    :data:`RESUME_MAY_CHANGE` must equal the run's saved one (its default, or ``defaults``', for a field
    the run predates), and each value in ``same`` the checkpoint's own where it has one. The datasets
    are compared by content where the run recorded it, so they may have moved."""
    saved = {**(defaults or {}), **json.loads(state["train_config"])}
    by_content = "data_hash" in state
    for key, wanted in json.loads(json.dumps(config.to_dict())).items():
        if key in RESUME_MAY_CHANGE or (by_content and key in ("data", "val_data")):
            continue
        before = saved.get(key, default_of(type(config), key))
        if before != wanted:
            raise UcapError(f"--resume: the run in {out} was started with {flag_name(key)} {before}, not "
                            f"{wanted}; resume with the run's settings or choose another --out")
    for key, wanted in same.items():
        if key in state and state[key] != wanted:
            if key in ("data_hash", "val_data_hash"):
                field = key.removesuffix("_hash")
                raise UcapError(f"--resume: {flag_name(field)} {getattr(config, field) or 'none'} is not the dataset "
                                f"the run in {out} was started with (another content)")
            raise UcapError(f"--resume: the run in {out} has {key} {state[key]!r}, not {wanted!r}")


