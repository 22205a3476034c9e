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

**Partial views** (``egocentric`` and ``pixels`` agents, :mod:`ucap.core.observations`): the policy sees
a frame stack, the current view and the :data:`ucap.core.observations.HISTORY` ``- 1`` before it (zeros
before the episode's first frame: :class:`FrameStack` when acting, the windows' ``history`` when
training), on channels, with the observed direction as constant planes: what left the view a few steps
ago, the target among it, is still an input. Those policies have no grounding stage (its target, the
cell the episode went to, is a cell of the whole grid).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ucap.core.embodiments import NUM_PRIMITIVES, UNION, get_embodiment
from ucap.core.errors import UcapError
from ucap.core.grid import agent_pose, normalize
from ucap.core.observations import FULL, HISTORY, direction_planes, network_frames
from ucap.core.pretrained import resolve
from ucap.core.runtime import load_checkpoint, load_weights
from ucap.models.grounding import CellGrounding, heat_plane
from ucap.models.text import MissionTable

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
    grounding: bool = False  # a grounding stage (ucap.models.grounding) whose goal map is one more input plane
    observation: str = FULL  # what the agents see (ucap.core.observations)
    history: int = 1  # frames stacked on channels: the current one and those before it (partial views)

    def to_dict(self) -> dict:
        """What a checkpoint records (a full-view policy's record as before observation spaces)."""
        d = asdict(self)
        return {k: v for k, v in d.items() if k not in ("observation", "history")} if self.observation == FULL else d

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
        planes = 7 + int(config.grounding) if config.observation == FULL else 3 * config.history + 4
        self.stem = nn.Sequential(nn.Conv2d(planes, c, 3, padding=1), nn.BatchNorm2d(c), nn.ReLU(),
                                  nn.Conv2d(c, c, 3, padding=1), nn.BatchNorm2d(c), nn.ReLU())
        self.films = nn.ModuleList([_FiLM(c, cond_dim) for _ in range(config.film_layers)])
        self.trunk = nn.Sequential(nn.Linear(c, c), nn.ReLU())
        if config.variant == "union":
            self.heads = nn.ModuleDict({"union": nn.Linear(c, NUM_PRIMITIVES)})
        else:
            self.heads = nn.ModuleDict({k: nn.Linear(c, len(v)) for k, v in config.agents.items()})

    def features(self, frames: torch.Tensor, text: torch.Tensor, agents: torch.Tensor,
                 directions: torch.Tensor | None = None) -> torch.Tensor:
        """``frames`` ``(B, X, Y, 3)``; a partial view's ``(B, history, X, Y, 3)`` and its current ``directions``."""
        if self.config.observation == FULL:
            planes = [normalize(frames[:, None])[:, :, 0], agent_pose(frames)]  # (B, 3 + 4, X, Y)
        else:
            if directions is None or frames.ndim != 5 or frames.shape[1] != self.config.history:
                raise UcapError(f"a {self.config.observation} policy takes a stack of {self.config.history} "
                                "views and the current direction")
            stack = network_frames(frames, self.config.observation)  # (B, 3, K, X, Y)
            planes = [stack.flatten(1, 2), direction_planes(directions, stack.shape[3:]).to(stack)]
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

    def forward(self, frames: torch.Tensor, text: torch.Tensor, agents: torch.Tensor,
                directions: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Every head's logits for every sample (so DDP sees all parameters used)."""
        features = self.features(frames, text, agents, directions)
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

    @property
    def observation(self) -> str:
        """What the policy's agents see (a partial view's policy acts on :class:`FrameStack` stacks)."""
        return self.net.config.observation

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
    def act(self, frames: np.ndarray, missions: list[str], agent, directions: np.ndarray | None = None) -> np.ndarray:
        """Actions for ``frames`` (a partial view's: :class:`FrameStack` stacks and ``directions``)."""
        emb = get_embodiment(agent)
        config = self.net.config
        if emb.observation != config.observation:
            raise UcapError(f"this policy acts on {config.observation} observations; agent {emb.name!r} sees "
                            f"{emb.observation}")
        head = head_of(config, emb.id)
        if config.variant == "sa" and str(emb.id) not in config.agents:
            raise UcapError(f"this sa policy is for another agent, not {emb.name!r}")
        if config.variant == "heads" and head not in config.agents:
            head = borrowed_head(config, emb)
        frames_t = torch.as_tensor(np.asarray(frames)).to(self.device)
        agents = torch.full((len(frames),), emb.id, device=self.device)
        text = torch.from_numpy(self.text.lookup(missions)).to(self.device)
        dirs = None if directions is None else torch.as_tensor(np.asarray(directions)).to(self.device)
        logits = self.net.logits(self.net.features(frames_t, text, agents, dirs), head)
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


class FrameStack:
    """The last ``history`` views of each of a batch of envs, zeros before an episode's first frame: what a
    partial-view policy acts on (the training windows' ``history`` pads the same way)."""

    def __init__(self, history: int = HISTORY):
        self.history, self.frames = history, None

    def reset(self, obs: list[dict], indices=None) -> None:
        """A new episode in the envs ``indices`` (None: all): their stacks are emptied."""
        shape = np.asarray(obs[0]["image"]).shape
        if self.frames is None or len(self.frames) != len(obs) or indices is None:
            self.frames = np.zeros((len(obs), self.history, *shape), dtype=np.uint8)
        else:
            self.frames[list(indices)] = 0

    def push(self, obs: list[dict], indices) -> np.ndarray:
        """Append the current views of envs ``indices``; their stacks ``(len(indices), history, X, Y, C)``."""
        idx = list(indices)
        self.frames[idx] = np.roll(self.frames[idx], -1, axis=1)
        self.frames[idx, -1] = np.stack([obs[i]["image"] for i in idx])
        return self.frames[idx].copy()


# --- training ---------------------------------------------------------------------------------


