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

import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ucap.data.store import Dataset
from ucap.data.windows import WindowLoader
from ucap.errors import UcapError
from ucap.text import MissionTable
from ucap.training import LoopConfig, Run, fit, load_weights, open_run, resumable_batches
from ucap.planner.checkpoint import CHECKPOINT_FORMAT, OLD_RUN_DEFAULTS, saved_planner_config
from ucap.planner.conditioning import Conditioner, load_examples
from ucap.planner.edm import EDMConfig
from ucap.planner.model import (
    UNET_PRESETS,
    PlannerConfig,
    build_denoiser,
    build_loss,
)


@dataclass(kw_only=True)
class TrainConfig(LoopConfig):
    """A planner training run. Defaults are the ``default`` preset (sized for CPUs)."""

    data: str
    out: str
    conditioning: str = "action-space"
    codec: str = "field"  # ucap.planner.codec: raw (the reference), onehot or field (generate only what can change)
    layout: str = "stacked"  # time (3D U-Net, the reference) or stacked (frames on channels, 2D U-Net)
    text: str = "bias"  # instruction input: bias (the reference) or planes (normalised, also broadcast as input planes;
    # measured no better, README "Planner quality per CPU-minute")
    goal_loss: float = 0.1  # > 0 adds a grounding stage (PlannerConfig.goal_head) trained by cross-entropy, with
    # this weight, to point at the cell of the object the episode ends facing; 0 = off (the reference)
    film: bool = True  # condition the U-Net by FiLM (scale and shift) rather than an added bias (the reference)
    noise_mean: float = 0.8  # training noise levels: ln(sigma) ~ N(noise_mean, noise_std^2) (EDM's P_mean, P_std;
    # the reference's -1.2 spends most steps denoising; the policy is learned at high noise)
    noise_std: float = 1.2
    val_data: str | None = None  # default: every 20th training episode is held out
    examples: str | None = None
    preset: str = "default"
    encoder: str = "minilm"
    val_batches: int = 8
    ema: float = 0.999


#: Training presets: hyper-parameters that go with each network size.
TRAIN_PRESETS = {
    "default": {},
    # REFERENCE.md section 6: Adam lr 2e-5, batch 64, no EMA; 500k-1M steps on a GPU.
    "reference": {"lr": 2e-5, "warmup": 0, "schedule": "constant", "ema": 0.0, "batch_size": 64,
                  "grad_clip": 0.0, "codec": "raw", "layout": "time",
                  "text": "bias", "film": False, "noise_mean": -1.2, "goal_loss": 0.0},
    "wide": {},
    "tiny": {"batch_size": 16},
}


#: Settings a resumed run must keep (the rest of its config may change, e.g. --steps).
RESUME_KEYS = ("conditioning", "preset", "batch_size", "seed", "encoder", "codec", "layout", "text", "goal_loss")


def apply_preset(config: TrainConfig, explicit: set[str]) -> TrainConfig:
    """Fill every field the user did not set explicitly from the preset."""
    if config.preset not in TRAIN_PRESETS:
        raise UcapError(f"unknown preset {config.preset!r}; known: {', '.join(TRAIN_PRESETS)}")
    values = {k: v for k, v in TRAIN_PRESETS[config.preset].items() if k not in explicit}
    return replace(config, **values)


# --- the training loop --------------------------------------------------------------------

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
            target = conditioner.target(batch, device)
            with torch.autocast(device.type, dtype=amp, enabled=amp is not None):
                loss = loss_fn(denoiser, target, generator=gen, **conditioner(batch, ds.missions, rng, device))
            losses.append(float(loss.mean()))
    return float(np.mean(losses)) if losses else float("nan")


def train_planner(config: TrainConfig, resume: bool = False, progress: bool = True,
                  stop_at: int | None = None, init: dict | None = None) -> Path:
    """Train (or, with ``resume``, continue) a planner run; returns the run directory.

    ``stop_at`` ends this call early at that step, with a checkpoint, as an
    interruption would (the run is still ``config.steps`` long). ``init`` (a
    planner checkpoint) starts from its EMA weights and network: finetuning.
    """
    training = open_run(config, CHECKPOINT_FORMAT, resume=resume, defaults=OLD_RUN_DEFAULTS,
                        same={key: getattr(config, key) for key in RESUME_KEYS})
    data, episodes, val, val_episodes = training.data, training.episodes, training.val, training.val_episodes
    rank, state = training.rank, training.state
    net_config = replace(UNET_PRESETS[config.preset] if config.preset in UNET_PRESETS else UNET_PRESETS["default"],
                         scale_shift=config.film)
    missions = training.missions
    texts = MissionTable(config.encoder, missions)
    if state is not None:  # resuming: the run's own config wins
        planner_config = saved_planner_config(state)
    elif init is not None:
        planner_config = saved_planner_config(init)
        if list(planner_config.grid) != list(data.grid) or planner_config.text_dim != texts.dim:
            raise UcapError(f"--from: the planner is for a {planner_config.grid} grid with {planner_config.text_dim}-d "
                            f"instructions, the data is {data.grid} with {texts.dim}-d ({config.encoder})")
    else:
        planner_config = PlannerConfig(grid=tuple(data.grid), conditioning=config.conditioning,
                                       text_dim=texts.dim, unet=net_config, codec=config.codec, layout=config.layout,
                                       text=config.text, goal_head=config.goal_loss > 0,
                                       edm=EDMConfig(P_mean=config.noise_mean, P_std=config.noise_std))
    if config.goal_loss > 0 and not planner_config.goal_head:
        raise UcapError("--goal-loss: the planner being continued has no grounding stage; use --goal-loss 0")
    examples = {}
    if planner_config.conditioning == "example":
        if not config.examples:
            raise UcapError("--conditioning example needs --examples PATH (see `ucap data examples`)")
        examples = load_examples(config.examples, planner_config.example_frames)
    conditioner = Conditioner(planner_config, texts, examples)

    if len(episodes) < config.batch_size:
        raise UcapError(f"the dataset has fewer episodes ({len(episodes)}) than one batch ({config.batch_size})")
    loss_fn = build_loss(planner_config)
    goals = torch.from_numpy(data.final_front_cells()) if config.goal_loss > 0 else None
    if goals is not None and not planner_config.goal_head:
        raise UcapError("--goal-loss needs a planner with a goal head (this run was started without one)")

    def loss(model, batch, rng, gen):
        target = conditioner.target(batch, gen.device)
        value = loss_fn(model, target, generator=gen, **conditioner(batch, data.missions, rng, gen.device)).mean()
        if goals is not None:  # the network's goal map after the same forward pass
            logits = getattr(model, "module", model).net.goal_logits.float().flatten(1)
            goal = goals[torch.as_tensor(batch["episode"], dtype=torch.long)].to(logits.device)
            value = value + config.goal_loss * F.cross_entropy(logits, goal, ignore_index=-1)
        return value

    def batches(start_step):
        return resumable_batches(lambda epoch: WindowLoader(data, batch_size=config.batch_size, window=4,
                                                            episodes=episodes, seed=[config.seed, rank, epoch]),
                                 start_step)

    def validate(ema, amp):
        return {"val_loss": validation_loss(ema, val, conditioner, config, ema_device(ema), amp, val_episodes)}

    torch.manual_seed(config.seed)
    model = build_denoiser(planner_config)
    if init is not None and state is None:
        load_weights(model, init["ema"], "--from", "planner config")
    run = Run(kind=CHECKPOINT_FORMAT, out=training.out, model=model, loss=loss, batches=batches,
              validate=validate, desc="train planner", meta={
                  "level": data.level, "grid": list(data.grid), "planner": planner_config.to_dict(),
                  "planner_config": json.dumps(planner_config.to_dict()),
                  "train_config": json.dumps(config.to_dict()), "missions": missions, "text": torch.from_numpy(texts.vectors),
                  "encoder": config.encoder})
    return fit(run, config, state=state, progress=progress, stop_at=stop_at)


def ema_device(module: torch.nn.Module) -> torch.device:
    return next(module.parameters()).device


