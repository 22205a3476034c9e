"""Training the imitation-learning baselines (:mod:`ucap.models.il`) on expert transitions: every variant
(``sa``, ``union``, ``heads``) through the shared loop, with the grounding stage's loss and task-preserving
relabelling where configured; finetuning continues these runs (:mod:`ucap.train.finetune`). On a
partial-view agent's data each sample is a frame stack (the windows' ``history``), as the policy acts.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ucap.core.embodiments import get_embodiment
from ucap.core.errors import UcapError
from ucap.core.observations import HISTORY
from ucap.core.options import option
from ucap.core.resources import check_model_memory
from ucap.core.runtime import load_weights
from ucap.data.augment import AUGMENT_HELP, AUGMENTATIONS, TaskPermutation
from ucap.data.windows import WindowLoader
from ucap.models.grounding import grounding_loss
from ucap.models.il import CHECKPOINT_FORMAT, OLD_RUN_DEFAULTS, VARIANTS, PolicyConfig, PolicyNet, head_of, legal_logits
from ucap.models.text import ENCODER_HELP, MissionTable
from ucap.train.loop import RUN_DIR_HELP, LoopConfig, Run, fit, open_run, resumable_batches

#: What picks ``best.pt`` (and the plateau) among the validations: the metric :func:`il_run`'s ``validate`` returns.
SELECTIONS = {"error": "val_error", "loss": "val_loss"}
#: Runs that predate ``select`` picked their weights by the loss: resuming them keeps that.
_RESUME_DEFAULTS = {**OLD_RUN_DEFAULTS, "select": "loss"}

# --- training ---------------------------------------------------------------------------------

@dataclass(kw_only=True)
class ILTrainConfig(LoopConfig):
    data: str = option(help="training dataset (plain or pooled)", metavar="PATH")
    out: str = option(help=RUN_DIR_HELP, metavar="DIR")
    variant: str = option("union", "sa = one agent's own action space; union = all 19 primitives with the agent "
                                   "as input (masked to its legal actions when acting); heads = a shared trunk "
                                   "with one head per agent", choices=VARIANTS)
    agent: str | None = option(None, "train on this agent's episodes only (none: every agent in the data; an sa "
                                     "policy needs exactly one)")
    val_data: str | None = option(None, "validation dataset (none: every 20th episode is held out)",
                                  metavar="PATH")
    encoder: str = option("minilm", ENCODER_HELP)
    # Chosen on validation layouts: docs/experiments/il-ablations.md.
    channels: int = option(32, "convolution width", minimum=1, maximum=1024)
    goal_loss: float = option(0.1, "weight of the grounding stage: a map of the instruction's object that feeds "
                                   "the policy, trained on the cell the expert went to (0: no grounding stage, "
                                   "the paper's network)", minimum=0)
    augment: str = option("colors+types", AUGMENT_HELP, choices=AUGMENTATIONS)
    # Each run trains to a validation plateau (patience) or the cap: the pooled quick set's union policy reaches
    # its plateau at 7,000 steps (docs/experiments/il-ablations.md#the-step-cap).
    steps: int = 10_000
    val_every: int = 250
    ckpt_every: int = 250
    patience: int | None = option(4, "stop once the validation score that --select names has not improved for "
                                     "this many validations in a row (a plateau: the run is finished; none: every "
                                     "step)", minimum=1)
    batch_size: int = 256
    lr: float = 1e-3
    warmup: int = 50
    log_every: int = 50
    val_batches: int = option(8, "batches of the validation loss", minimum=1)
    # The validation cross-entropy rises with overconfidence while the actions still improve: on small data it
    # stopped runs long before their best success (docs/experiments/il-ablations.md#what-picks-the-weights).
    select: str = option("error", "what picks best.pt and the plateau: error = the share of validation actions "
                                  "the policy gets wrong (its argmax), loss = their cross-entropy (what every run saved "
                                  "before this option used)",
                         choices=SELECTIONS)


def train_il(config: ILTrainConfig, resume: bool = False, progress: bool = True, stop_at: int | None = None,
             init: dict | None = None) -> Path:
    """Train an IL policy on every transition of the data; ``init`` starts from another run's weights."""
    run, state = il_run(config, resume, init)
    return fit(run, config, state=state, progress=progress, stop_at=stop_at)


def il_run(config: ILTrainConfig, resume: bool = False, init: dict | None = None) -> tuple[Run, dict | None]:
    """What :func:`train_il` hands :func:`ucap.train.loop.fit`: the run and the state it resumes from."""
    agents = None if config.agent is None else [config.agent]  # train on that agent's episodes only
    training = open_run(config, CHECKPOINT_FORMAT, agents=agents, resume=resume, defaults=_RESUME_DEFAULTS)
    data, val, present = training.data, training.val, training.agents
    if config.variant == "sa" and len(present) > 1:
        raise UcapError("an sa policy is for one agent: pass --agent (the data has several)")
    partial = data.observation != "full"
    if data.observation == "pixels" and config.augment != "none":
        raise UcapError(f"--augment {config.augment} relabels minigrid codes; pixels are RGB: use --augment none")
    if partial and config.goal_loss > 0:
        raise UcapError(f"--goal-loss: the grounding stage finds the goal cell of the whole grid; this data is "
                        f"{data.observation} (an agent's own partial view): use --goal-loss 0")
    history = HISTORY if partial else 1
    relabel = TaskPermutation(config.augment, list(data.missions))
    missions = list(dict.fromkeys([*training.missions, *relabel.vocabulary()]))
    text = MissionTable(config.encoder, missions)
    agents_table = {str(a): get_embodiment(a).actions for a in present}
    if init is not None:
        base = PolicyConfig.from_dict(json.loads(init["policy_config"]))
        agents_table = {**base.agents, **agents_table}
    policy_config = PolicyConfig(variant=config.variant, grid=tuple(data.grid), text_dim=text.dim,
                                 agents=agents_table, channels=config.channels, grounding=config.goal_loss > 0,
                                 observation=data.observation, history=history)
    if training.state is not None:
        policy_config = PolicyConfig.from_dict(json.loads(training.state["policy_config"]))
    if config.goal_loss > 0 and not policy_config.grounding:
        raise UcapError("--goal-loss: the policy being continued has no grounding stage; use --goal-loss 0")
    goals = {id(ds): torch.from_numpy(ds.final_front_cells()) for ds in (data, val)} if config.goal_loss else {}
    check_model_memory(lambda: PolicyNet(policy_config), "lower --channels")
    torch.manual_seed(config.seed)  # the initial weights depend on the seed only
    net = PolicyNet(policy_config)
    if init is not None and training.state is None:  # a new head (finetuning) starts untrained
        load_weights(net, init["ema"], "--from", "policy", strict=False)

    def step_loss(model, batch, ds, rng=None, wrong=None):
        device = next(model.parameters()).device  # the batch comes as numpy: onto the model's device
        now = history - 1  # the current frame of each sample (after its stack)
        frames = batch["frames"][:, :history] if partial else batch["frames"][:, 0]
        words = [ds.missions[m] for m in batch["mission"].tolist()]
        if rng is not None and config.augment != "none":
            frames, words = relabel(frames, batch["mission"], rng)
        frames = torch.as_tensor(frames).to(device)
        text_rows = torch.from_numpy(text.lookup(words)).to(device)
        directions = torch.as_tensor(batch["directions"][:, now]).to(device) if partial else None
        outputs = model(frames, text_rows, torch.as_tensor(batch["agent"]).to(device), directions)
        total = 0.0
        for a in np.unique(batch["agent"]).tolist():
            pick = batch["agent"] == a
            rows = outputs[head_of(policy_config, a)][torch.as_tensor(pick).to(device)]
            logits, actions = legal_logits(policy_config, rows, a)
            local = {g: i for i, g in enumerate(actions)}
            labels = torch.tensor([local[int(g)] for g in batch["actions"][pick, now]], device=device)
            total = total + F.cross_entropy(logits.float(), labels, reduction="sum")
            if wrong is not None:  # validation counts the actions the policy would get wrong
                wrong.append(int((logits.argmax(dim=1) != labels).sum()))
        goal_loss = torch.zeros(())
        if goals:  # the goal map of the same forward pass
            goal = goals[id(ds)][torch.as_tensor(batch["episode"], dtype=torch.long)]
            goal_loss = grounding_loss(getattr(model, "module", model).goal_logits, goal)
        return total / len(frames), goal_loss

    def loss(model, batch, rng, gen):
        action_loss, goal_loss = step_loss(model, batch, data, rng)
        return action_loss + config.goal_loss * goal_loss

    def batches(start_step):
        return resumable_batches(lambda epoch: training.loader(config.batch_size, [config.seed, training.rank, epoch],
                                                               window=2, every_start=True, history=history - 1),
                                 start_step)

    @torch.no_grad()
    def validate(model, amp):
        model.eval()
        losses, goal_losses, wrong, seen = [], [], [], 0
        for k, batch in enumerate(WindowLoader(val, batch_size=config.batch_size, window=2, history=history - 1,
                                               episodes=training.val_episodes,
                                               every_start=True, seed=0, drop_last=False)):
            if k >= config.val_batches:
                break
            action_loss, goal_loss = step_loss(model, batch, val, wrong=wrong)
            seen += len(batch["agent"])
            losses.append(float(action_loss))
            goal_losses.append(float(goal_loss))
        model.train()
        return {"val_loss": float(np.mean(losses)), "val_error": sum(wrong) / seen,
                "val_goal_loss": float(np.mean(goal_losses))}

    run = Run(kind=CHECKPOINT_FORMAT, out=training.out, model=net, loss=loss, batches=batches, validate=validate,
              best=SELECTIONS[config.select],
              desc=f"train il {config.variant}", meta={
                  **training.meta, "policy_config": json.dumps(policy_config.to_dict()),
                  "train_config": json.dumps(config.to_dict()), "missions": missions, "text": torch.from_numpy(text.vectors),
                  "encoder": config.encoder})
    return run, training.state
