"""Inverse dynamics models: which of *this agent's* actions turns grid ``s`` into grid ``s'``.

One small network per agent, as in the reference (the authors' code):
the two frames stacked on channels, a 3x3 convolution, residual blocks, a
global pool and a linear layer over the agent's legal actions; unlike the
reference it also sees the frames' difference and the agent's pose as a
one-hot direction map, and pools by mean and max (see :class:`IVDNet`). Outputs
are local action indices, mapped back to the 19 global primitive ids
(training: :mod:`ucap.train.ivd`). ``load_ivds(DIR)`` finds the IVDs of
``ucap train ivd --agent all`` (one per agent, in ``DIR/<agent name>/``).

``--agent universal`` trains **one IVD for every agent** instead: over all 19
primitives, on every agent's transitions, each sample's logits masked to its
agent's legal actions. The primitives mean the same move for every agent, so
the network learns what each one does to a grid, and it labels an agent it
never saw (masked to that agent's actions) as long as each of its primitives
was seen in some training agent: a new agent then needs no data at all.

**Partial views** (an ``egocentric`` or ``pixels`` agent, :mod:`ucap.core.observations`): the IVD reads
the agent's own two consecutive views, which hold no agent cell, so the two pose maps are replaced by the
two observed directions (minigrid's compass) as constant one-hot planes: a turn rotates the view and
changes the compass, a wsad move says which way it faced. The network is otherwise the same.
"""

from __future__ import annotations

import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ucap.core.embodiments import Embodiment, get_embodiment
from ucap.core.errors import UcapError
from ucap.core.grid import agent_pose_normalized
from ucap.core.observations import FULL, direction_planes, network_frames
from ucap.core.pretrained import resolve
from ucap.core.runtime import load_checkpoint, load_weights
from ucap.data.store import Dataset
from ucap.data.windows import WindowLoader

CHECKPOINT_FORMAT = "ucap-ivd"
UNIVERSAL = "universal"  # --agent: one IVD for every agent


@dataclass(frozen=True)
class IVDConfig:
    agent: str
    actions: tuple[int, ...]
    grid: tuple[int, int]
    channels: int = 128
    blocks: int = 1
    universal: bool = False  # over all primitives, for any agent (masked to its legal actions)
    observation: str = FULL  # what the agent sees (ucap.core.observations): its frames and their directions

    def to_dict(self) -> dict:
        """What a checkpoint records (a full-view IVD's record as before observation spaces)."""
        d = asdict(self)
        return {k: v for k, v in d.items() if k != "observation"} if self.observation == FULL else d

    @classmethod
    def from_dict(cls, d: dict) -> "IVDConfig":
        return cls(**{**d, "actions": tuple(d["actions"]), "grid": tuple(d["grid"])})


class _ResBlock(nn.Module):
    def __init__(self, channels: int):
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1)

    def forward(self, x):
        return x + self.conv2(F.relu(self.conv1(F.relu(x))))


class IVDNet(nn.Module):
    """``(s, s')`` as ``(B, 3, X, Y)`` normalised frames -> logits over the agent's actions.

    Input channels: both frames, their difference and both agent poses
    (one-hot direction at the agent's cell; for a partial view, both observed
    directions as constant planes); 3x3 convolution, residual blocks, global
    mean and max pooling, linear head.
    """

    def __init__(self, config: IVDConfig):
        super().__init__()
        self.config = config
        self.inp = nn.Conv2d(17, config.channels, 3, padding=1)
        self.blocks = nn.Sequential(*[_ResBlock(config.channels) for _ in range(config.blocks)])
        self.head = nn.Linear(2 * config.channels, len(config.actions))

    def forward(self, before: torch.Tensor, after: torch.Tensor, directions: torch.Tensor | None = None
                ) -> torch.Tensor:
        """``directions`` ``(B, 2)``: the observed directions of both frames (partial views only)."""
        if self.config.observation == FULL:
            poses = [agent_pose_normalized(before), agent_pose_normalized(after)]
        else:
            if directions is None:
                raise UcapError(f"a {self.config.observation} IVD labels views with their directions: give them")
            poses = [direction_planes(directions[:, k], before.shape[2:]).to(before) for k in (0, 1)]
        x = torch.cat([before, after, after - before, *poses], dim=1)
        h = F.relu(self.blocks(self.inp(x)))
        return self.head(torch.cat([h.mean(dim=(2, 3)), h.amax(dim=(2, 3))], dim=1))


def _pair(frames: np.ndarray, observation: str = FULL) -> tuple[torch.Tensor, torch.Tensor]:
    """uint8 windows ``(B, 2, X, Y, 3)`` -> normalised ``(B, 3, X, Y)`` before / after."""
    x = network_frames(frames, observation)  # (B, 3, 2, X, Y)
    return x[:, :, 0], x[:, :, 1]


class IVD:
    """A trained IVD for one agent."""

    def __init__(self, net: IVDNet, embodiment: Embodiment, level: str, metrics: dict | None = None):
        self.net, self.embodiment, self.level = net.eval(), embodiment, level
        self.metrics = metrics or {}
        self._global = torch.tensor(net.config.actions)
        self._legal = None  # a universal IVD acting for one agent: which of its outputs that agent has
        self.device = torch.device("cpu")

    def for_agent(self, agent) -> "IVD":
        """This universal IVD labelling ``agent``'s transitions: its outputs masked to the agent's actions."""
        emb = get_embodiment(agent)
        if not self.net.config.universal:
            raise UcapError(f"this IVD is agent {self.embodiment.name!r}'s; only a universal IVD labels others")
        view = IVD(self.net, emb, self.level, self.metrics)
        view._legal, view.device = torch.tensor([a in emb.action_set for a in self.net.config.actions]), self.device
        return view

    def to(self, device) -> "IVD":
        """Run the network on ``device``; :meth:`predict` still takes and returns numpy arrays."""
        self.device = torch.device(device)
        self.net.to(self.device)
        return self

    @classmethod
    def load(cls, path: str | Path) -> "IVD":
        path = Path(path)
        ckpt = load_checkpoint(path / "best.pt" if path.is_dir() else path, CHECKPOINT_FORMAT)
        config = IVDConfig.from_dict(json.loads(ckpt["ivd_config"]))
        net = load_weights(IVDNet(config), ckpt["ema"], path, "IVD config")
        emb = get_embodiment(config.agent)
        if not config.universal and emb.observation != config.observation:
            raise UcapError(f"{path}: agent {config.agent!r} now sees {emb.observation}, the IVD was trained on "
                            f"{config.observation} observations")
        if emb.actions != config.actions:
            raise UcapError(f"{path}: agent {config.agent!r} now has actions {list(emb.actions)}, the IVD was "
                            f"trained for {list(config.actions)}")
        if path.is_dir():
            _note_if_unfinished(path)
        return cls(net, emb, ckpt["level"], ckpt.get("metrics"))

    @torch.no_grad()
    def predict(self, before: np.ndarray, after: np.ndarray, directions: np.ndarray | None = None) -> np.ndarray:
        """Global primitive ids for transitions ``before -> after`` (uint8 ``(B, X, Y, 3)`` each; a partial
        view's IVD also takes both frames' observed ``directions``, ``(B, 2)``)."""
        frames = torch.as_tensor(np.stack([before, after], axis=1)).to(self.device)  # uint8 over the bus
        x = network_frames(frames, self.net.config.observation)
        dirs = None if directions is None else torch.as_tensor(np.asarray(directions)).to(self.device)
        logits = self.net(x[:, :, 0], x[:, :, 1], dirs)
        if self._legal is not None:
            logits = logits.masked_fill(~self._legal.to(logits.device), -torch.inf)
        return self._global[logits.argmax(dim=1).cpu()].numpy()


def _note_if_unfinished(run: Path) -> None:
    """A note when the run's ``last.pt`` stopped before its ``--steps`` without a plateau (interrupted, or
    ``--max-minutes``): its IVD may label plans badly, and nothing else would say why."""
    last = run / "last.pt"
    if not last.exists():
        return  # a kept model (e.g. pretrained): finished by how it was kept
    state = load_checkpoint(last, CHECKPOINT_FORMAT)
    steps = json.loads(state["train_config"]).get("steps")
    if isinstance(steps, int) and state["step"] < steps and not state.get("plateau"):
        print(f"ucap: note: the IVD in {run} is unfinished (step {state['step']} of {steps}); continue it with "
              "`ucap train ivd ... --resume`", file=sys.stderr)


class AnyAgentIVDs(dict):
    """IVDs by agent id where one universal IVD serves every agent without one of its own."""

    def __init__(self, universal: IVD, own: dict[int, IVD] | None = None):
        super().__init__(own or {})
        self.universal = universal
        self.own_ids = frozenset(own or {})  # the agents with an IVD of their own (``--label auto``)

    def __contains__(self, agent_id) -> bool:
        return True

    def __missing__(self, agent_id) -> IVD:
        self[agent_id] = view = self.universal.for_agent(agent_id)
        return view


def load_ivds(path: str | Path) -> dict[int, IVD]:
    """IVDs by agent id: ``path`` is one IVD run, a directory of per-agent runs or ``pretrained:<name>``;
    a universal IVD run gives an :class:`AnyAgentIVDs` (every agent)."""
    path = Path(resolve(path, "ivd"))
    if (path / "best.pt").exists() or path.is_file():
        ivd = IVD.load(path)
        return AnyAgentIVDs(ivd) if ivd.net.config.universal else {ivd.embodiment.id: ivd}
    runs = sorted(p for p in path.glob("*/best.pt"))
    if not runs:
        raise UcapError(f"no IVD under {path} (expected {path}/<agent>/best.pt from `ucap train ivd`)")
    ivds = [IVD.load(p) for p in runs]
    return {ivd.embodiment.id: ivd for ivd in ivds}


# --- training --------------------------------------------------------------------------------


def _legal_mask(net: IVDNet, agents: np.ndarray, device) -> torch.Tensor:
    """``(B, outputs)``: which outputs of a universal IVD each sample's agent has."""
    table = {a: [p in get_embodiment(int(a)).action_set for p in net.config.actions] for a in np.unique(agents)}
    return torch.tensor([table[a] for a in agents.tolist()], device=device)


def action_logits(net: IVDNet, batch: dict, device) -> torch.Tensor:
    """The network's logits for a batch of windows (a universal IVD's masked to each sample's agent);
    ``net`` may be wrapped by DDP."""
    inner = getattr(net, "module", net)
    before, after = _pair(batch["frames"], inner.config.observation)
    directions = torch.as_tensor(batch["directions"][:, :2]).to(device)
    logits = net(before.to(device), after.to(device), directions).float()
    if inner.config.universal:
        logits = logits.masked_fill(~_legal_mask(inner, batch["agent"], device), -torch.inf)
    return logits


@torch.no_grad()
def accuracy(net: IVDNet, ds: Dataset, episodes: np.ndarray, batch_size: int = 1024) -> tuple[float, float]:
    """(accuracy, mean cross-entropy) of ``net`` over every transition of ``episodes``."""
    emb_actions = {a: i for i, a in enumerate(net.config.actions)}
    correct = total = 0
    losses = []
    device = next(net.parameters()).device
    for batch in WindowLoader(ds, batch_size=batch_size, window=2, episodes=episodes, every_start=True,
                              drop_last=False, seed=0):
        labels = torch.tensor([emb_actions[int(a)] for a in batch["actions"][:, 0]], device=device)
        logits = action_logits(net, batch, device)
        losses.append(float(F.cross_entropy(logits, labels, reduction="sum")))
        correct += int((logits.argmax(1) == labels).sum())
        total += len(labels)
    return (correct / total if total else float("nan")), (sum(losses) / total if total else float("nan"))


