"""Imitation-learning baselines: BabyAI-style policies trained on expert transitions.

A convolutional encoder of the grid, FiLM layers conditioned on the
instruction embedding (the planner's encoder and cache), a global max pool
and an MLP head. It works on any grid size (the reference hard-codes 8x8).
Variants (the authors' code):

* ``sa``: one policy per agent, over its own action space;
* ``union``: one policy over all 19 primitives, with the agent given as input
  (a one-hot over agent ids joined to the instruction for FiLM);
* ``heads``: a shared trunk and one head per agent, over that agent's actions.

Rule for ``union`` (decided here; the reference lets an illegal pick fall
through as a no-op): a union policy acts with its logits *masked to the
agent's legal actions*, so it always picks the best legal action. A
``heads`` policy asked to act for an agent it has no head for (an unseen
agent, before finetuning) borrows the head of the training agent that shares
most legal actions with it, masked to the shared actions.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ucap.data.windows import WindowLoader
from ucap.embodiments import NUM_PRIMITIVES, UNION, get_embodiment
from ucap.augment import AUGMENT_HELP, AUGMENTATIONS, TaskPermutation
from ucap.errors import UcapError
from ucap.grid import agent_pose, normalize
from ucap.grounding import CellGrounding, grounding_loss, heat_plane
from ucap.options import option
from ucap.pretrained import resolve
from ucap.text import ENCODER_HELP, MissionTable
from ucap.training import (RUN_DIR_HELP, LoopConfig, Run, fit, load_checkpoint, load_weights, open_run,
                           resumable_batches)

CHECKPOINT_FORMAT = "ucap-il"
VARIANTS = ("sa", "union", "heads")
AGENT_SLOTS = 32  # size of the union policy's agent one-hot
#: What runs saved before an option existed used (the paper's network, no relabelling, every step).
OLD_RUN_DEFAULTS = {"goal_loss": 0.0, "augment": "none", "patience": None}


@dataclass(frozen=True)
class PolicyConfig:
    variant: str
    grid: tuple[int, int]
    text_dim: int
    agents: dict[str, tuple[int, ...]] = field(default_factory=dict)  # agent id (str) -> its actions
    channels: int = 64
    film_layers: int = 2
    grounding: bool = False  # a grounding stage (ucap.grounding) whose goal map is one more input plane

    @classmethod
    def from_dict(cls, d: dict) -> "PolicyConfig":
        return cls(**{**d, "grid": tuple(d["grid"]), "agents": {k: tuple(v) for k, v in d["agents"].items()}})


class _FiLM(nn.Module):
    def __init__(self, channels: int, cond_dim: int):
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1)
        self.norm = nn.BatchNorm2d(channels)
        self.film = nn.Linear(cond_dim, 2 * channels)

    def forward(self, x, cond):
        gamma, beta = self.film(cond).chunk(2, dim=1)
        h = F.relu(self.conv1(x))
        h = self.norm(self.conv2(h)) * gamma[:, :, None, None] + beta[:, :, None, None]
        return x + F.relu(h)


class PolicyNet(nn.Module):
    """``(grid, instruction embedding, agent ids)`` -> logits (per head)."""

    def __init__(self, config: PolicyConfig):
        super().__init__()
        if config.variant not in VARIANTS:
            raise UcapError(f"unknown variant {config.variant!r}; choose from {', '.join(VARIANTS)}")
        self.config = config
        c = config.channels
        cond_dim = config.text_dim + (AGENT_SLOTS if config.variant == "union" else 0)
        if config.grounding:
            self.grounding = CellGrounding(config.text_dim)
        self.goal_logits: torch.Tensor | None = None  # (B, X, Y) of the last forward, for the auxiliary loss
        self.stem = nn.Sequential(nn.Conv2d(7 + int(config.grounding), c, 3, padding=1), nn.BatchNorm2d(c), nn.ReLU(),
                                  nn.Conv2d(c, c, 3, padding=1), nn.BatchNorm2d(c), nn.ReLU())
        self.films = nn.ModuleList([_FiLM(c, cond_dim) for _ in range(config.film_layers)])
        self.trunk = nn.Sequential(nn.Linear(c, c), nn.ReLU())
        if config.variant == "union":
            self.heads = nn.ModuleDict({"union": nn.Linear(c, NUM_PRIMITIVES)})
        else:
            self.heads = nn.ModuleDict({k: nn.Linear(c, len(v)) for k, v in config.agents.items()})

    def features(self, frames: torch.Tensor, text: torch.Tensor, agents: torch.Tensor) -> torch.Tensor:
        planes = [normalize(frames[:, None])[:, :, 0], agent_pose(frames)]  # (B, 3 + 4, X, Y)
        if self.config.grounding:
            self.goal_logits = self.grounding(frames, text)
            planes.append(heat_plane(self.goal_logits))
        h = self.stem(torch.cat(planes, dim=1))
        cond = text
        if self.config.variant == "union":
            rows = torch.tensor([agent_row(self.config, a) for a in agents.tolist()], device=agents.device)
            cond = torch.cat([text, F.one_hot(rows, AGENT_SLOTS).float()], dim=1)
        for film in self.films:
            h = film(h, cond)
        return self.trunk(h.amax(dim=(2, 3)))

    def logits(self, features: torch.Tensor, head: str) -> torch.Tensor:
        return self.heads[head](features)

    def forward(self, frames: torch.Tensor, text: torch.Tensor, agents: torch.Tensor) -> dict[str, torch.Tensor]:
        """Every head's logits for every sample (so DDP sees all parameters used)."""
        features = self.features(frames, text, agents)
        return {name: head(features) for name, head in self.heads.items()}


def agent_row(config: PolicyConfig, agent_id: int) -> int:
    """The row of an agent in the union policy's agent one-hot (:data:`AGENT_SLOTS` rows). An id below it is
    its own row (the built-in agents, and user agents recorded with an older small id), so every trained
    policy computes as before. A larger id (a user agent's name hash) takes the rows from the top down, in
    the order the policy met those agents (training, then finetuning, which appends), so a trained row
    never moves; an agent the policy never met takes the next row, untrained as an unseen agent's row is."""
    if agent_id < AGENT_SLOTS:
        return agent_id
    wide = [int(a) for a in config.agents if int(a) >= AGENT_SLOTS]
    k = wide.index(agent_id) if agent_id in wide else len(wide)
    row = AGENT_SLOTS - 1 - k
    small = {int(a) for a in config.agents if int(a) < AGENT_SLOTS}
    if row <= UNION.id or row in small:  # the built-in rows, or an older user agent's own
        raise UcapError(f"the union policy's agent input has {AGENT_SLOTS} rows and no free one for agent "
                        f"{get_embodiment(agent_id).name!r}; train on fewer agents (or use --variant heads)")
    return row


def head_of(config: PolicyConfig, agent_id: int) -> str:
    return "union" if config.variant == "union" else str(agent_id)


def legal_logits(config: PolicyConfig, logits: torch.Tensor, agent_id: int) -> tuple[torch.Tensor, tuple[int, ...]]:
    """Logits over the agent's legal actions (and those action ids), whatever the variant."""
    emb = get_embodiment(agent_id)
    if config.variant == "union":
        return logits[:, list(emb.actions)], emb.actions
    return logits, config.agents[str(agent_id)]


class Policy:
    """A trained IL policy: ``act(frames, missions, agent)`` -> global primitive ids."""

    def __init__(self, net: PolicyNet, text: MissionTable, level: str):
        self.net, self.text, self.level = net.eval(), text, level
        self.device = torch.device("cpu")

    def to(self, device) -> "Policy":
        """Run the network on ``device``; :meth:`act` still takes and returns numpy arrays."""
        self.device = torch.device(device)
        self.net.to(self.device)
        return self

    @classmethod
    def load(cls, path: str | Path) -> "Policy":
        """From a run directory (its ``best.pt``), a checkpoint file or ``pretrained:<name>``."""
        path = Path(resolve(path, "policy"))
        ckpt = load_checkpoint(path / "best.pt" if path.is_dir() else path, CHECKPOINT_FORMAT)
        net = PolicyNet(PolicyConfig.from_dict(json.loads(ckpt["policy_config"])))
        load_weights(net, ckpt["ema"], path, "policy config")
        return cls(net, MissionTable(ckpt["encoder"], list(ckpt["missions"]), ckpt["text"].numpy()), ckpt["level"])

    @torch.no_grad()
    def act(self, frames: np.ndarray, missions: list[str], agent) -> np.ndarray:
        emb = get_embodiment(agent)
        config = self.net.config
        head = head_of(config, emb.id)
        if config.variant == "sa" and str(emb.id) not in config.agents:
            raise UcapError(f"this sa policy is for another agent, not {emb.name!r}")
        if config.variant == "heads" and head not in config.agents:
            head = borrowed_head(config, emb)
        frames_t = torch.as_tensor(np.asarray(frames)).to(self.device)
        agents = torch.full((len(frames),), emb.id, device=self.device)
        text = torch.from_numpy(self.text.lookup(missions)).to(self.device)
        logits = self.net.logits(self.net.features(frames_t, text, agents), head)
        if head == head_of(config, emb.id):
            logits, actions = legal_logits(config, logits, emb.id)
        else:  # a borrowed head: only the actions the agent also has
            actions = config.agents[head]
            shared = torch.tensor([a in emb.actions for a in actions], device=self.device)
            logits = logits.masked_fill(~shared, -torch.inf)
        return np.asarray(actions)[logits.argmax(dim=1).cpu().numpy()]


def borrowed_head(config: PolicyConfig, emb) -> str:
    """The head a heads policy acts with for an agent it has no head for (before finetuning): the
    training agent's head that shares most legal actions with it, masked to those actions."""
    shared = {h: len(set(acts) & set(emb.actions)) for h, acts in config.agents.items()}
    head = max(shared, key=lambda h: (shared[h], -int(h)))
    if shared[head] == 0:
        raise UcapError(f"this heads policy shares no action with agent {emb.name!r}; finetune it first")
    return head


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
    channels: int = option(32, "convolution width", minimum=1)
    goal_loss: float = option(0.1, "weight of the grounding stage: a map of the instruction's object that feeds "
                                   "the policy, trained on the cell the expert went to (0: no grounding stage, "
                                   "the paper's network)", minimum=0)
    augment: str = option("colors+types", AUGMENT_HELP, choices=AUGMENTATIONS)
    # Each run trains to a validation plateau (patience) or the cap: at 2,000 steps IL-SA-Large and -Small
    # score 0.98 on validation layouts; the pooled policies gain 0.02 in validation loss from 1,000 more.
    steps: int = 2000
    val_every: int = 250
    ckpt_every: int = 250
    patience: int | None = 4
    batch_size: int = 256
    lr: float = 1e-3
    warmup: int = 50
    log_every: int = 50
    val_batches: int = option(8, "batches of the validation loss", minimum=1)


def train_il(config: ILTrainConfig, resume: bool = False, progress: bool = True, stop_at: int | None = None,
             init: dict | None = None) -> Path:
    """Train an IL policy on every transition of the data; ``init`` starts from another run's weights."""
    run, state = il_run(config, resume, init)
    return fit(run, config, state=state, progress=progress, stop_at=stop_at)


def il_run(config: ILTrainConfig, resume: bool = False, init: dict | None = None) -> tuple[Run, dict | None]:
    """What :func:`train_il` hands :func:`ucap.training.fit`: the run and the state it resumes from."""
    agents = None if config.agent is None else [config.agent]  # train on that agent's episodes only
    training = open_run(config, CHECKPOINT_FORMAT, agents=agents, resume=resume, defaults=OLD_RUN_DEFAULTS)
    data, val, present = training.data, training.val, training.agents
    if config.variant == "sa" and len(present) > 1:
        raise UcapError("an sa policy is for one agent: pass --agent (the data has several)")
    relabel = TaskPermutation(config.augment, list(data.missions))
    missions = list(dict.fromkeys([*training.missions, *relabel.vocabulary()]))
    text = MissionTable(config.encoder, missions)
    agents_table = {str(a): get_embodiment(a).actions for a in present}
    if init is not None:
        base = PolicyConfig.from_dict(json.loads(init["policy_config"]))
        agents_table = {**base.agents, **agents_table}
    policy_config = PolicyConfig(variant=config.variant, grid=tuple(data.grid), text_dim=text.dim,
                                 agents=agents_table, channels=config.channels, grounding=config.goal_loss > 0)
    if training.state is not None:
        policy_config = PolicyConfig.from_dict(json.loads(training.state["policy_config"]))
    if config.goal_loss > 0 and not policy_config.grounding:
        raise UcapError("--goal-loss: the policy being continued has no grounding stage; use --goal-loss 0")
    goals = {id(ds): torch.from_numpy(ds.final_front_cells()) for ds in (data, val)} if config.goal_loss else {}
    torch.manual_seed(config.seed)  # the initial weights depend on the seed only
    net = PolicyNet(policy_config)
    if init is not None and training.state is None:  # a new head (finetuning) starts untrained
        load_weights(net, init["ema"], "--from", "policy", strict=False)

    def step_loss(model, batch, ds, rng=None):
        device = next(model.parameters()).device  # the batch comes as numpy: onto the model's device
        frames, words = batch["frames"][:, 0], [ds.missions[m] for m in batch["mission"].tolist()]
        if rng is not None and config.augment != "none":
            frames, words = relabel(frames, batch["mission"], rng)
        frames = torch.as_tensor(frames).to(device)
        text_rows = torch.from_numpy(text.lookup(words)).to(device)
        outputs = model(frames, text_rows, torch.as_tensor(batch["agent"]).to(device))
        total = 0.0
        for a in np.unique(batch["agent"]).tolist():
            pick = batch["agent"] == a
            rows = outputs[head_of(policy_config, a)][torch.as_tensor(pick).to(device)]
            logits, actions = legal_logits(policy_config, rows, a)
            local = {g: i for i, g in enumerate(actions)}
            labels = torch.tensor([local[int(g)] for g in batch["actions"][pick, 0]], device=device)
            total = total + F.cross_entropy(logits.float(), labels, reduction="sum")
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
                                                               window=2, every_start=True), start_step)

    @torch.no_grad()
    def validate(model, amp):
        model.eval()
        losses, goal_losses = [], []
        for k, batch in enumerate(WindowLoader(val, batch_size=config.batch_size, window=2,
                                               episodes=training.val_episodes,
                                               every_start=True, seed=0, drop_last=False)):
            if k >= config.val_batches:
                break
            action_loss, goal_loss = step_loss(model, batch, val)
            losses.append(float(action_loss))
            goal_losses.append(float(goal_loss))
        model.train()
        return {"val_loss": float(np.mean(losses)), "val_goal_loss": float(np.mean(goal_losses))}

    run = Run(kind=CHECKPOINT_FORMAT, out=training.out, model=net, loss=loss, batches=batches, validate=validate,
              desc=f"train il {config.variant}", meta={
                  **training.meta, "policy_config": json.dumps(asdict(policy_config)),
                  "train_config": json.dumps(config.to_dict()), "missions": missions, "text": torch.from_numpy(text.vectors),
                  "encoder": config.encoder})
    return run, training.state
