"""Training the planner: EDM on windows of 4 frames from a (pooled) expert dataset.

One run = one directory::

    OUT/config.json     the resolved training and planner config
    OUT/last.pt         everything needed to resume (weights, EMA, optimiser, step)
    OUT/best.pt         EMA weights with the lowest validation loss (what sampling loads)
    OUT/log.jsonl       one JSON line per logged step / validation
    OUT/tb/             TensorBoard events

``--steps`` is the total length of the run: the same command with
``--resume`` finishes it. All randomness of step ``s`` is derived from
``(seed, rank, s)`` and the data order of epoch ``e`` from ``(seed, rank,
e)``, so a run interrupted and resumed on CPU ends with the same weights as
an uninterrupted one. Checkpoints are plain tensors and JSON loaded with
``torch.load(weights_only=True)``: loading one never runs code from the file.

Under ``torchrun`` the same command trains with DistributedDataParallel
(gloo on CPU, nccl on GPUs); each rank reads its own shard of the episodes,
and only rank 0 writes checkpoints and logs.
"""

from __future__ import annotations

import copy
import hashlib
import json
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

from ucap.data.examples import pad_front
from ucap.data.store import Dataset, open_dataset
from ucap.data.windows import WindowLoader
from ucap.errors import UcapError
from ucap.training import (
    CHECKPOINT_VERSION,
    Logger,
    autocast_dtype,
    init_distributed,
    lr_factor,
    resolve_device,
    save_checkpoint,
)
from ucap.training import load_checkpoint as _load_checkpoint
from ucap.planner.model import (
    UNET_PRESETS,
    PlannerConfig,
    agent_condition,
    build_denoiser,
    build_loss,
    count_parameters,
    normalize,
)

CHECKPOINT_FORMAT = "ucap-planner"


@dataclass
class TrainConfig:
    """A planner training run. Defaults are the ``default`` preset (sized for CPUs)."""

    data: str
    out: str
    conditioning: str = "action-space"
    val_data: str | None = None  # default: every 20th training episode is held out
    examples: str | None = None
    preset: str = "default"
    steps: int = 2000
    batch_size: int = 64
    lr: float = 1e-3
    warmup: int = 100
    schedule: str = "cosine"
    weight_decay: float = 0.0
    ema: float = 0.999
    grad_clip: float = 1.0
    precision: str = "auto"
    encoder: str = "minilm"
    seed: int = 0
    log_every: int = 25
    val_every: int = 250
    val_batches: int = 8
    ckpt_every: int = 250
    device: str = "auto"
    check_replicas: bool = False  # each rank writes a digest of its final weights (to check DDP)

    def to_dict(self) -> dict:
        return asdict(self)


#: Training presets: hyper-parameters that go with each network size.
TRAIN_PRESETS = {
    "default": {},
    # REFERENCE.md section 6: Adam lr 2e-5, batch 64, no EMA; 500k-1M steps on a GPU.
    "reference": {"lr": 2e-5, "warmup": 0, "schedule": "constant", "ema": 0.0, "batch_size": 64,
                  "grad_clip": 0.0},
    "tiny": {"batch_size": 16},
}


def apply_preset(config: TrainConfig, explicit: set[str]) -> TrainConfig:
    """Fill every field the user did not set explicitly from the preset."""
    if config.preset not in TRAIN_PRESETS:
        raise UcapError(f"unknown preset {config.preset!r}; known: {', '.join(TRAIN_PRESETS)}")
    values = {k: v for k, v in TRAIN_PRESETS[config.preset].items() if k not in explicit}
    return replace(config, **values)


# --- conditioning inputs ---------------------------------------------------------------

@dataclass
class Conditioner:
    """Turns a batch of windows into the network's conditioning inputs."""

    config: PlannerConfig
    missions: list[str]
    text_table: torch.Tensor                    # (num_missions, text_dim), rows in ``missions`` order
    examples: dict[int, np.ndarray] = field(default_factory=dict)  # agent id -> (K, E, X, Y, 3) uint8
    encoder: str = "minilm"                     # to embed instructions unseen in training

    def __post_init__(self):
        self.row = {m: i for i, m in enumerate(self.missions)}

    def __call__(self, batch: dict, vocabulary: list[str], rng: np.random.Generator | None,
                 device: torch.device) -> dict:
        """``batch["mission"]`` indexes ``vocabulary`` (the dataset's missions)."""
        rows = torch.tensor([self.row[vocabulary[m]] for m in np.asarray(batch["mission"]).tolist()])
        cond = {"x0": normalize(batch["frames"][:, :1])[:, :, 0].to(device), "text": self.text_table[rows].to(device)}
        agent = agent_condition(self.config, batch["agent"])
        if agent is not None:
            cond["agent"] = agent.to(device)
        if self.config.conditioning == "example":
            cond["example"] = normalize(self.example_frames(batch["agent"], rng)).to(device)
        return cond

    def example_frames(self, agents, rng: np.random.Generator | None) -> np.ndarray:
        out = []
        for a in np.asarray(agents).tolist():
            if a not in self.examples:
                raise UcapError(f"no example trajectory for agent {a}; pass --examples with that agent")
            bank = self.examples[a]
            out.append(bank[0 if rng is None else rng.integers(len(bank))])
        return np.stack(out)


def load_examples(path: str, length: int) -> dict[int, np.ndarray]:
    """Example trajectories by agent id, front-padded to ``length`` frames."""
    ds = open_dataset(path)
    bank: dict[int, list[np.ndarray]] = {}
    for i in range(ds.num_episodes):
        ep = ds.episode(i)
        bank.setdefault(ep["agent"], []).append(pad_front(ep["frames"], length))
    return {a: np.stack(v) for a, v in bank.items()}


def text_table(encoder_spec: str, missions: list[str]) -> torch.Tensor:
    from ucap.text import embed_missions

    return torch.from_numpy(embed_missions(encoder_spec, missions))


# --- the training loop --------------------------------------------------------------------

def load_checkpoint(path: str | Path) -> dict:
    return _load_checkpoint(path, CHECKPOINT_FORMAT)


def _step_seed(config: TrainConfig, rank: int, step: int) -> int:
    return (config.seed * 1_000_003 + rank * 7_919 + step) % (2 ** 63)


def _epoch_loader(ds: Dataset, episodes: np.ndarray, config: TrainConfig, rank: int, epoch: int) -> WindowLoader:
    return WindowLoader(ds, batch_size=config.batch_size, window=4, episodes=episodes,
                        seed=[config.seed, rank, epoch])


def _batches(ds: Dataset, episodes: np.ndarray, config: TrainConfig, rank: int, start_step: int):
    """Endless batches; batch ``k`` of the stream is the same whether or not the run was resumed."""
    per_epoch = len(_epoch_loader(ds, episodes, config, rank, 0))
    if per_epoch == 0:
        raise UcapError(f"the dataset has fewer episodes ({len(episodes)}) than one batch ({config.batch_size})")
    epoch, skip = divmod(start_step, per_epoch)
    while True:
        for k, batch in enumerate(_epoch_loader(ds, episodes, config, rank, epoch)):
            if k >= skip:
                yield batch
        epoch, skip = epoch + 1, 0


def validation_loss(denoiser, ds: Dataset, conditioner: Conditioner, config: TrainConfig,
                    device: torch.device, amp: torch.dtype | None, episodes: np.ndarray | None = None) -> float:
    """Mean EDM loss of the EMA weights on fixed windows with fixed noise (comparable across steps)."""
    loss_fn = build_loss(conditioner.config)
    loader = WindowLoader(ds, batch_size=min(config.batch_size, len(episodes) if episodes is not None else
                                             ds.num_episodes), window=4, seed=12345, episodes=episodes)
    losses = []
    with torch.no_grad():
        for k, batch in enumerate(loader):
            if k >= config.val_batches:
                break
            rng = np.random.default_rng(k)
            gen = torch.Generator(device=device).manual_seed(k)
            target = normalize(batch["frames"][:, 1:]).to(device)
            with torch.autocast(device.type, dtype=amp, enabled=amp is not None):
                loss = loss_fn(denoiser, target, generator=gen, **conditioner(batch, ds.missions, rng, device))
            losses.append(float(loss.mean()))
    return float(np.mean(losses)) if losses else float("nan")


def train_planner(config: TrainConfig, resume: bool = False, progress: bool = True,
                  stop_at: int | None = None) -> Path:
    """Train (or, with ``resume``, continue) a planner run; returns the run directory.

    ``stop_at`` ends this call early at that step, with a checkpoint, as an
    interruption would (the run is still ``config.steps`` long).
    """
    device = resolve_device(config.device)
    ddp = init_distributed(device)
    out = Path(config.out)
    data = open_dataset(config.data)
    val = open_dataset(config.val_data) if config.val_data else None
    if val is not None and (val.level != data.level):
        raise UcapError(f"validation data is from {val.level}, training data from {data.level}")
    net_config = UNET_PRESETS[config.preset] if config.preset in UNET_PRESETS else UNET_PRESETS["default"]

    # Resume: the run's own config wins, and it must match what was asked for.
    state = None
    if resume and (out / "last.pt").exists():
        state = load_checkpoint(out / "last.pt")
        saved = json.loads(state["train_config"])
        for key in ("conditioning", "preset", "batch_size", "seed", "encoder"):
            if saved[key] != getattr(config, key):
                raise UcapError(f"--resume: the run in {out} has {key}={saved[key]!r}, not {getattr(config, key)!r}")
        planner_config = PlannerConfig.from_dict(json.loads(state["planner_config"]))
        if list(planner_config.grid) != list(data.grid):
            raise UcapError(f"--resume: the run in {out} is for a {planner_config.grid} grid, the data is {data.grid}")
    elif (out / "last.pt").exists() and not resume:
        raise UcapError(f"{out} already holds a run; use --resume to continue it or choose another --out")

    missions = sorted(set(data.missions) | set(val.missions if val else []))
    texts = text_table(config.encoder, missions)
    if state is None:
        planner_config = PlannerConfig(grid=tuple(data.grid), conditioning=config.conditioning,
                                       text_dim=texts.shape[1], unet=net_config)
    examples = {}
    if planner_config.conditioning == "example":
        if not config.examples:
            raise UcapError("--conditioning example needs --examples PATH (see `ucap data examples`)")
        examples = load_examples(config.examples, planner_config.example_frames)
    conditioner = Conditioner(planner_config, missions, texts, examples, config.encoder)

    torch.manual_seed(config.seed)
    denoiser = build_denoiser(planner_config).to(device)
    ema = copy.deepcopy(denoiser).requires_grad_(False)
    optimizer = torch.optim.AdamW(denoiser.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    start, best_val = 0, float("inf")
    if state is not None:
        denoiser.load_state_dict(state["model"])
        ema.load_state_dict(state["ema"])
        optimizer.load_state_dict(state["optimizer"])
        start, best_val = int(state["step"]), float(state["best_val"])
    model = denoiser
    if ddp.world > 1:
        model = torch.nn.parallel.DistributedDataParallel(denoiser)
    amp = autocast_dtype(config.precision, device)
    loss_fn = build_loss(planner_config)

    # Without --val-data, every 20th episode is held out for the validation loss.
    held_out = None
    if val is None and data.num_episodes >= 40:
        val, held_out = data, np.arange(0, data.num_episodes, 20)
    train_episodes = np.setdiff1d(np.arange(data.num_episodes), held_out) if held_out is not None \
        else np.arange(data.num_episodes)
    episodes = train_episodes[ddp.rank::ddp.world]
    if ddp.main:
        out.mkdir(parents=True, exist_ok=True)
        (out / "config.json").write_text(json.dumps({
            "train": config.to_dict(), "planner": planner_config.to_dict(), "level": data.level,
            "parameters": count_parameters(denoiser), "world_size": ddp.world,
            "precision": str(amp).replace("torch.", "") if amp else "float32", "device": str(device)}, indent=2))
    logger = Logger(out, enabled=ddp.main)
    bar = tqdm(total=config.steps, initial=start, desc="train planner", unit="step", dynamic_ncols=True,
               disable=not (progress and ddp.main), mininterval=1.0)

    def checkpoint(step: int, val_loss: float | None) -> None:
        nonlocal best_val
        if not ddp.main:
            return
        meta = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "level": data.level,
                "grid": list(data.grid), "planner_config": json.dumps(planner_config.to_dict()),
                "train_config": json.dumps(config.to_dict()), "missions": missions, "text": texts,
                "encoder": config.encoder, "step": step}
        save_checkpoint(out / "last.pt", {**meta, "model": denoiser.state_dict(), "ema": ema.state_dict(),
                                          "optimizer": optimizer.state_dict(), "best_val": best_val})
        if val_loss is not None and val_loss <= best_val:
            best_val = val_loss
            save_checkpoint(out / "best.pt", {**meta, "ema": ema.state_dict(), "val_loss": val_loss})
        elif not (out / "best.pt").exists():
            save_checkpoint(out / "best.pt", {**meta, "ema": ema.state_dict(), "val_loss": val_loss})

    batches = _batches(data, episodes, config, ddp.rank, start)
    started, window_loss = time.perf_counter(), []
    end = config.steps if stop_at is None else min(stop_at, config.steps)
    for step in range(start, end):
        batch = next(batches)
        rng = np.random.default_rng(_step_seed(config, ddp.rank, step))
        gen = torch.Generator(device=device).manual_seed(_step_seed(config, ddp.rank, step))
        for group in optimizer.param_groups:
            group["lr"] = config.lr * lr_factor(step, config.steps, config.warmup, config.schedule)
        target = normalize(batch["frames"][:, 1:]).to(device)
        with torch.autocast(device.type, dtype=amp, enabled=amp is not None):
            loss = loss_fn(model, target, generator=gen, **conditioner(batch, data.missions, rng, device)).mean()
        if not torch.isfinite(loss):
            raise UcapError(f"the training loss became {loss.item()} at step {step}; stopping without "
                            "writing a checkpoint (lower --lr?)")
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if config.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(denoiser.parameters(), config.grad_clip)
        optimizer.step()
        with torch.no_grad():
            decay = config.ema if config.ema > 0 else 0.0
            for p_ema, p in zip(ema.parameters(), denoiser.parameters()):
                p_ema.lerp_(p, 1.0 - decay)
        window_loss.append(loss.item())
        done = step + 1
        bar.update(1)
        if done % config.log_every == 0 or done == config.steps:
            rate = (done - start) / (time.perf_counter() - started)
            record = {"step": done, "loss": float(np.mean(window_loss)), "lr": optimizer.param_groups[0]["lr"],
                      "steps_per_s": rate}
            bar.set_postfix(loss=f"{record['loss']:.4f}", refresh=False)
            logger.log(record)
            window_loss = []
        val_loss = None
        if val is not None and (done % config.val_every == 0 or done == config.steps) and ddp.main:
            val_loss = validation_loss(ema, val, conditioner, config, device, amp, held_out)
            logger.log({"step": done, "val_loss": val_loss})
        if done % config.ckpt_every == 0 or done == end:
            checkpoint(done, val_loss)
            if ddp.world > 1:
                dist.barrier()
    bar.close()
    logger.close()
    if config.check_replicas:
        digest = hashlib.sha256(b"".join(t.detach().cpu().numpy().tobytes() for t in denoiser.state_dict().values()))
        (out / f"replica-{ddp.rank}.sha256").write_text(digest.hexdigest())
    if ddp.world > 1:
        dist.barrier()
    return out
