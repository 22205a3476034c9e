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

import functools
import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from ucap.core.errors import UcapError
from ucap.core.options import option
from ucap.core.runtime import load_checkpoint, load_weights
from ucap.data.augment import AUGMENT_HELP, AUGMENTATIONS, TaskPermutation
from ucap.data.observed import require_full
from ucap.data.store import Dataset
from ucap.data.windows import WindowLoader
from ucap.models.grounding import grounding_loss
from ucap.models.planner.checkpoint import CHECKPOINT_FORMAT, OLD_RUN_DEFAULTS, saved_planner_config
from ucap.models.planner.codec import CODECS
from ucap.models.planner.conditioning import Conditioner, load_examples
from ucap.models.planner.edm import DistillationLoss, EDMConfig
from ucap.models.planner.model import (
    ACTION_ENCODINGS,
    CONDITIONINGS,
    LAYOUTS,
    PLANNER_PRESETS,
    TEXT_INPUTS,
    PlannerConfig,
    build_denoiser,
    build_loss,
)
from ucap.models.planner.route import ROUTES, descent_accuracy, route_loss, route_targets
from ucap.models.text import ENCODER_HELP, MissionTable
from ucap.train.loop import RUN_DIR_HELP, LoopConfig, Run, fit, open_run, resumable_batches


@dataclass(kw_only=True)
class TrainConfig(LoopConfig):
    """A planner training run. Defaults are the efficient planner (sized for CPUs)."""

    data: str = option(help="training dataset (e.g. pooled-train.zarr)", metavar="PATH")
    out: str = option(help=RUN_DIR_HELP, metavar="DIR")
    conditioning: str = option("action-space", "agent conditioning", choices=CONDITIONINGS)
    codec: str = option("field", "frame representation: field or onehot = generate only the agent's pose and the "
                                 "doors, the layout is copied from the current grid; raw = every cell's codes (the "
                                 "reference); see ucap.models.planner.codec", choices=CODECS)
    layout: str = option("stacked", "stacked = planned frames on the channels of a 2D U-Net; time = 3D U-Net over "
                                    "a time axis (the reference)", choices=LAYOUTS)
    text: str = option("bias", "how the instruction enters: bias = projected into the conditioning vector (the "
                               "reference); planes = layer-normalised first and also broadcast as input planes "
                               "(measured no better)", choices=TEXT_INPUTS)
    action_encoding: str = option("mask", "action-space conditioning: mask = the 19-bit legal vector through a "
                                          "linear layer (the paper); primitives = a set encoder over what each "
                                          "legal primitive does (turn, facing, step), for unseen agents",
                                  choices=ACTION_ENCODINGS)
    goal_loss: float = option(0.1, "weight of the grounding stage: a map of the instruction's object that feeds "
                                   "the U-Net, trained to point at the cell each episode ends facing (0 = off, the "
                                   "reference)", minimum=0)
    route: str = option("none", "route learning (ucap.models.planner.route), for the maze: input = a small route stage "
                                "predicts every cell's distance in moves to the instruction's object and feeds it "
                                "to the U-Net; head = the U-Net predicts it beside the plan; none = off. The distances "
                                "are learned from the layout; with --warm-start or finetuning from a planner "
                                "without one, the stage is added", choices=ROUTES)
    route_loss: float = option(1.0, "weight of the route loss (with --route)", minimum=0)
    window: int = option(0, "plan only a square of this many cells a side around the agent, pasted back into the "
                            "grid (0 = the whole grid); the grounding and route stages still read the whole grid. "
                            "For the maze: the denoiser's part of a step then costs about what an 8x8 step does "
                            "(ucap.models.planner.window), but --route input adds a stage over the whole grid that "
                            "costs as much again (see --noise-draws). With --warm-start or finetuning, a nonzero "
                            "value replaces the source planner's (at most the grid's side)", minimum=0, maximum=64)
    noise_draws: int = option(1, "noise levels drawn per window: the denoiser learns each window at this many noise "
                                 "levels, while the grounding and route stages, which read only the window's current "
                                 "grid, run once for them all. --batch-size counts the denoiser's samples, so a batch "
                                 "holds batch-size / noise-draws windows. It pays where those stages are dear: in the "
                                 "maze the route stage costs as much as the denoiser (docs/performance.md)", minimum=1)
    augment: str = option("none", AUGMENT_HELP, choices=AUGMENTATIONS)
    film: bool = option(True, "condition the U-Net by FiLM, scale and shift, or (--no-film) an added bias (the "
                              "reference)")
    noise_mean: float = option(0.8, "training noise levels: ln(sigma) ~ N(mean, std^2), EDM's P_mean (the "
                                    "reference: -1.2 spends most steps denoising; the policy is learned at high "
                                    "noise)")
    noise_std: float = option(1.2, "EDM's P_std", minimum=0)
    val_data: str | None = option(None, "validation dataset (none: every 20th training episode is held out)",
                                  metavar="PATH")
    warm_start: str | None = option(None, "start from this planner's EMA weights and network (its own settings "
                                          "replace the network options above), also one trained on another "
                                          "level: the U-Net is convolutional, so 8x8 weights fit the 19x19 maze",
                                    metavar="PATH")
    examples: str | None = option(None, "example trajectories (needed by --conditioning example)", metavar="PATH")
    distill: str | None = option(None, "distil this planner (a run, checkpoint or pretrained:NAME) into one network "
                                       "evaluation: the run starts from its weights and network (they replace the "
                                       "network options above) and learns, from each batch's conditioning and "
                                       "noise, where its --distill-nfe sample ends; it then plans in one evaluation (on 8x8 as "
                                       "well as its 10-NFE source, 2.3x faster: docs/experiments/distillation.md)",
                                 metavar="PATH")
    distill_nfe: int = option(10, "network evaluations of the planner being distilled (DPM-Solver++(2M); the "
                                  "efficient inference: 10 on 8x8, 20 in the maze)", minimum=2,
                              maximum=1000)  # as --nfe
    preset: str = option("default", "network size and the hyper-parameters that go with it: reference = the "
                                    "paper's (~6M parameters, fills every option you do not set)",
                         choices=PLANNER_PRESETS)
    encoder: str = option("minilm", ENCODER_HELP)
    val_batches: int = option(8, "batches of the validation loss", minimum=1)
    # The quick scale's run (docs/results.md has what it costs).
    steps: int = 8000
    val_every: int = 1000
    ckpt_every: int = 1000
    ema: float = 0.999


def apply_preset(config: TrainConfig, explicit: set[str]) -> TrainConfig:
    """Fill every field the user did not set explicitly from the preset."""
    if config.preset not in PLANNER_PRESETS:
        raise UcapError(f"unknown preset {config.preset!r}; known: {', '.join(PLANNER_PRESETS)}")
    values = {k: v for k, v in PLANNER_PRESETS[config.preset].train.items() if k not in explicit}
    return replace(config, **values)


# --- the training loop --------------------------------------------------------------------

def validation_loss(denoiser, ds: Dataset, conditioner: Conditioner, config: TrainConfig,
                    device: torch.device, amp: torch.dtype | None, episodes: np.ndarray | None = None,
                    goals: torch.Tensor | None = None, loss_fn=None) -> dict:
    """Mean loss (EDM's, or the run's ``loss_fn``: a distillation's) of the EMA weights on fixed windows with
    fixed noise (comparable across steps); with ``goals`` (a planner with a route stage) also how often its
    route map points the right way."""
    loss_fn = loss_fn or build_loss(conditioner.config)
    loader = WindowLoader(ds, batch_size=min(config.batch_size, len(episodes) if episodes is not None else
                                             ds.num_episodes), window=4, seed=12345, episodes=episodes)
    losses, accuracies = [], []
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
            if goals is not None:
                goal = goals[torch.as_tensor(batch["episode"], dtype=torch.long)].numpy()
                accuracies.append(descent_accuracy(getattr(denoiser, "module", denoiser).net.route_pred,
                                                   route_targets(batch["frames"][:, 0], goal)))
    out = {"val_loss": float(np.mean(losses)) if losses else float("nan")}
    if accuracies:
        out["val_route_accuracy"] = float(np.nanmean(accuracies))
    return out


def train_planner(config: TrainConfig, resume: bool = False, progress: bool = True,
                  stop_at: int | None = None, init: dict | None = None) -> Path:
    """Train (or, with ``resume``, continue) a planner run; returns the run directory.

    ``stop_at`` ends this call early at that step, with a checkpoint, as an
    interruption would (the run is still ``config.steps`` long). ``init`` (a
    planner checkpoint) starts from its EMA weights and network: finetuning.
    """
    run, state = planner_run(config, resume, init)
    return fit(run, config, state=state, progress=progress, stop_at=stop_at)


def planner_run(config: TrainConfig, resume: bool = False, init: dict | None = None) -> tuple[Run, dict | None]:
    """What :func:`train_planner` hands :func:`ucap.train.loop.fit`: the run (model, loss, batches) and the
    state it resumes from (``benchmarks/roofline.py`` times its steps)."""
    training = open_run(config, CHECKPOINT_FORMAT, resume=resume, defaults=OLD_RUN_DEFAULTS)
    data, episodes, val, val_episodes = training.data, training.episodes, training.val, training.val_episodes
    require_full(data.observation, "the planner", "; planning in partial views is designed in docs/observations.md")
    if config.distill and config.warm_start:
        raise UcapError("--distill starts from the planner it distils: leave out --warm-start")
    teacher = warm_start(config.distill, tuple(data.grid)) if config.distill else None
    if init is None and training.state is None and (config.warm_start or teacher):  # resuming: the run's own weights
        init = teacher or warm_start(config.warm_start, tuple(data.grid))
    rank, state = training.rank, training.state
    net_config = replace(PLANNER_PRESETS[config.preset].unet, scale_shift=config.film)
    relabel = TaskPermutation(config.augment, list(data.missions))
    missions = list(dict.fromkeys([*training.missions, *relabel.vocabulary()]))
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
                                       action_encoding=config.action_encoding, route=config.route,
                                       window=config.window, edm=EDMConfig(P_mean=config.noise_mean, P_std=config.noise_std))
    if config.goal_loss > 0 and not planner_config.goal_head:
        raise UcapError("--goal-loss: the planner being continued has no grounding stage; use --goal-loss 0")
    if config.route != "none" and config.route != planner_config.route:  # (a resumed run keeps its --route)
        if planner_config.route != "none":
            raise UcapError(f"--route {config.route}: the planner being continued has --route {planner_config.route}")
        planner_config = replace(planner_config, route=config.route)  # a new route stage on the --from weights
    if config.window > max(data.grid):
        raise UcapError(f"--window {config.window} is larger than the grid ({data.grid[0]}x{data.grid[1]}); use at "
                        f"most {max(data.grid)}, or 0 for the whole grid")
    if state is None and config.window and config.window != planner_config.window:
        planner_config = replace(planner_config, window=config.window)  # the U-Net is convolutional: any window
    examples = {}
    if planner_config.conditioning == "example":
        if not config.examples:
            raise UcapError("--conditioning example needs --examples PATH (see `ucap data examples`)")
        examples = load_examples(config.examples, planner_config.example_frames)
    conditioner = Conditioner(planner_config, texts, examples)

    windows = config.batch_size // config.noise_draws  # per batch: each is drawn at noise_draws noise levels
    if config.batch_size % config.noise_draws:
        raise UcapError(f"--noise-draws {config.noise_draws} must divide --batch-size {config.batch_size}")
    if config.noise_draws > 1 and (teacher is not None or planner_config.route == "head"):
        raise UcapError("--noise-draws shares the conditioning between draws: not with --distill (its teacher "
                        "prepares its own) nor --route head (the U-Net predicts the route at every draw)")
    if len(episodes) < windows:
        raise UcapError(f"the dataset has fewer episodes ({len(episodes)}) than one batch ({windows} windows)")
    loss_fn = build_loss(planner_config)
    if teacher is not None:
        teacher_net = load_weights(build_denoiser(saved_planner_config(teacher)), teacher["ema"], "--distill",
                                   "planner config")
        loss_fn = DistillationLoss(teacher_net, config.distill_nfe, planner_config.edm)
    routed = planner_config.route != "none"
    goals = torch.from_numpy(data.final_front_cells()) if config.goal_loss > 0 or routed else None
    if config.goal_loss > 0 and not planner_config.goal_head:
        raise UcapError("--goal-loss needs a planner with a goal head (this run was started without one)")

    def loss(model, batch, rng, gen):
        if config.augment != "none":  # the same relabelling of every frame of a window and of its words
            frames, words = relabel(batch["frames"], batch["mission"], rng)
            batch = {**batch, "frames": frames}
            cond = conditioner.inputs(frames[:, 0], words, batch["agent"], rng, gen.device)
        else:
            cond = conditioner(batch, data.missions, rng, gen.device)
        target = conditioner.target(batch, gen.device)
        net = getattr(model, "module", model).net
        if config.noise_draws > 1:  # the conditioning once, the denoiser at noise_draws noise levels
            cond = {"prepared": net.prepare(**cond)["prepared"].repeated(config.noise_draws)}
            target = target.repeat(config.noise_draws, *(1,) * (target.dim() - 1))
        value = loss_fn(model, target, generator=gen, **cond).mean()
        if goals is not None:
            goal = goals[torch.as_tensor(batch["episode"], dtype=torch.long)]
        if config.goal_loss > 0:  # the network's goal map after the same forward pass
            value = value + config.goal_loss * grounding_loss(net.goal_logits, goal)
        if routed:  # its distances to the same goal, from the current grid's layout
            value = value + config.route_loss * route_loss(net.route_pred, route_targets(batch["frames"][:, 0],
                                                                                        goal.numpy()))
        return value

    def batches(start_step):
        return resumable_batches(lambda epoch: training.loader(windows, [config.seed, rank, epoch], window=4),
                                 start_step)

    val_goals = functools.cache(lambda: torch.from_numpy(val.final_front_cells()))

    def validate(ema, amp):
        return validation_loss(ema, val, conditioner, config, ema_device(ema), amp, val_episodes,
                               val_goals() if routed else None, loss_fn=loss_fn)

    torch.manual_seed(config.seed)
    model = build_denoiser(planner_config)
    if init is not None and state is None:
        added = planner_config.route != saved_planner_config(init).route
        load_weights(model, with_route_plane(init["ema"], model) if added else init["ema"], "--from",
                     "planner config", strict=not added)
    run = Run(kind=CHECKPOINT_FORMAT, out=training.out, model=model, loss=loss, batches=batches,
              validate=validate, desc="train planner", meta={
                  **training.meta, "planner": planner_config.to_dict(),
                  "planner_config": json.dumps(planner_config.to_dict()),
                  "train_config": json.dumps(config.to_dict()), "missions": missions, "text": torch.from_numpy(texts.vectors),
                  "encoder": config.encoder})
    return run, state


def with_route_plane(weights: dict, model: torch.nn.Module) -> dict:
    """Weights of a planner without a route stage for one with it: the U-Net's first convolution gets a zero
    weight for the new input plane (the last one), so the plans start as the source planner's."""
    key = "net.unet.inp.weight"
    wanted = model.state_dict()[key].shape
    if key not in weights or weights[key].shape == wanted:
        return weights
    grown = torch.zeros(wanted, dtype=weights[key].dtype)
    grown[:, :weights[key].shape[1]] = weights[key]
    return {**weights, key: grown}


def warm_start(path: str | Path, grid: tuple[int, int]) -> dict:
    """A planner checkpoint (a run directory's ``best.pt``, or ``pretrained:NAME``) as ``init`` for a run on
    ``grid``: every weight of the network is independent of the grid size, only its recorded grid changes."""
    from ucap.core.pretrained import resolve

    path = Path(resolve(path, "planner"))
    init = load_checkpoint(path / "best.pt" if path.is_dir() else path, CHECKPOINT_FORMAT)
    planner_config = json.loads(init["planner_config"])
    planner_config.setdefault("field_scale", float(planner_config["grid"][0]))  # its own grid's, if saved before
    planner_config["grid"] = list(grid)
    return {**init, "planner_config": json.dumps(planner_config)}


def ema_device(module: torch.nn.Module) -> torch.device:
    return next(module.parameters()).device


