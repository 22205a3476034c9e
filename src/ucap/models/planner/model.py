"""The planner: EDM denoiser of the next frames given the current frame, the instruction and the agent.

::

    x0 (current grid) ──┐
    instruction ── text encoder (cached) ── linear ──┐
    agent ── id embedding | action-space vector ──── + ── emb ──> 3D U-Net ──> F
    sigma ── c_noise ── sinusoids ── MLP ────────────┘        ^
    noisy future frames x1..x3 (c_in scaled) ++ x0 on channels ┘
    [example trajectory frames prepended along time, for "example"]

Frames go through a codec (:mod:`ucap.models.planner.codec`): ``raw`` normalises
every cell's codes as ``(x - 5) / 5`` (the authors' code); ``agent``
generates only what can change (the agent's pose, doors) and copies the
layout from the current grid. Tensors are ``(B, C, T, X, Y)``; with the
``stacked`` layout the planned frames are stacked on channels of a 2D U-Net.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ucap.core.embodiments import NUM_PRIMITIVES, get_embodiment, primitive_features
from ucap.core.errors import UcapError
from ucap.models.grounding import PLANNER_HEAT_PEAK, Grounding, heat_plane
from ucap.models.planner.codec import FIELD_SCALE, get_codec
from ucap.models.planner.edm import EDMConfig, EDMLoss, EDMPrecond
from ucap.models.planner.route import ROUTES, RouteStage
from ucap.models.planner.unet import UNet3D, UNetConfig, noise_embedding
from ucap.models.planner.window import crop_maps

CONDITIONINGS = ("none", "agent-id", "action-space", "example")
#: How frames meet the network: ``time`` keeps frames on a time axis (3D U-Net, the reference);
#: ``stacked`` puts the planned frames on the channel axis of a 2D U-Net (faster on CPUs).
LAYOUTS = ("time", "stacked")
#: How the instruction enters the network: ``bias`` projects the embedding into the U-Net's conditioning
#: vector (the reference); ``planes`` layer-normalises it first (sentence embeddings of different
#: instructions are close: cosine 0.8 for "red ball" vs "blue ball") and also broadcasts a projection of it
#: as extra input planes, so the first convolutions can match it against each cell's object and colour.
TEXT_INPUTS = ("bias", "planes")
#: How ``action-space`` conditioning encodes the legal set: ``mask`` = the 19-bit vector through a linear
#: layer (the paper; a primitive no training agent has keeps an untrained weight); ``primitives`` = a set
#: encoder over the legal primitives' descriptions (:func:`ucap.core.embodiments.primitive_features`), the mean
#: of a learned map of each, so a new combination of known moves is described by what its moves do.
ACTION_ENCODINGS = ("mask", "primitives")
TEXT_PLANES = 16
#: Frames planned ahead of the current one (the reference's 3); the oracle planner plans as many.
HORIZON = 3


@dataclass(frozen=True)
class PlannerPreset:
    """A network size and the training settings that go with it (``ucap train planner --preset``):
    ``train`` holds the :class:`ucap.train.planner.TrainConfig` fields it sets unless the user sets them."""

    unet: UNetConfig
    train: dict = field(default_factory=dict)


#: The planner presets: ``default`` is sized for CPUs, ``reference`` is the paper's network (~6M
#: parameters) and training (the authors' code: Adam lr 2e-5, batch 64, no EMA, raw codes, a 3D
#: U-Net; 500k-1M steps on a GPU), ``tiny`` is for tests.
PLANNER_PRESETS = {
    # Attention only at the coarse level: at 8x8 it cost 3.5x the training time (benchmarks/bench_planner.py).
    "default": PlannerPreset(UNetConfig(channels=32, channel_mult=(2, 2), num_res_blocks=1, heads=4, emb_dim=128,
                                        attention_from_level=1)),
    # The widths of an early prototype (64/128).
    "wide": PlannerPreset(UNetConfig(channels=64, channel_mult=(1, 2), num_res_blocks=1, heads=4, emb_dim=128,
                                     attention_from_level=1)),
    "reference": PlannerPreset(
        UNetConfig(channels=64, channel_mult=(2, 2), num_res_blocks=2, heads=4, emb_dim=256),
        {"lr": 2e-5, "warmup": 0, "schedule": "constant", "ema": 0.0, "batch_size": 64, "grad_clip": 0.0,
         "codec": "raw", "layout": "time", "text": "bias", "film": False, "noise_mean": -1.2, "goal_loss": 0.0}),
    "tiny": PlannerPreset(UNetConfig(channels=8, channel_mult=(1, 2), num_res_blocks=1, heads=2, emb_dim=32, groups=4),
                          {"batch_size": 16}),
}


@dataclass(frozen=True)
class PlannerConfig:
    grid: tuple[int, int]
    conditioning: str = "action-space"
    text_dim: int = 384
    unet: UNetConfig = field(default_factory=lambda: PLANNER_PRESETS["default"].unet)
    horizon: int = HORIZON
    example_frames: int = 10
    num_agent_ids: int = 32
    edm: EDMConfig = field(default_factory=EDMConfig)
    codec: str = "raw"  # see ucap.models.planner.codec
    layout: str = "time"
    text: str = "bias"  # how the instruction enters: see TEXT_INPUTS
    goal_head: bool = False  # a grounding stage: logits over cells of where the instruction's object is, whose
    # softmax enters the U-Net as an input plane (trained by TrainConfig.goal_loss)
    action_encoding: str = "mask"  # how action-space conditioning reads the legal set: see ACTION_ENCODINGS
    route: str = "none"  # how the planner learns each cell's distance to the goal: see ROUTES (ucap.models.planner.route)
    route_attention: bool = False  # the route stage's U-Net attends (runs saved before it was plain convolutions)
    # Cells per unit of the field codec. Runs from before it existed had the grid's size here, and a goal map
    # scaled by the grid (ucap.models.grounding.PLANNER_HEAT_PEAK): on 8x8 both are the same, elsewhere they refuse.
    field_scale: float = FIELD_SCALE
    window: int = 0  # plan a window of this many cells a side around the agent (0 = the whole grid); see
    # ucap.models.planner.window

    def __post_init__(self):
        if self.conditioning not in CONDITIONINGS:
            raise UcapError(f"unknown conditioning {self.conditioning!r}; choose from {', '.join(CONDITIONINGS)}")
        if self.layout not in LAYOUTS:
            raise UcapError(f"unknown layout {self.layout!r}; choose from {', '.join(LAYOUTS)}")
        if self.text not in TEXT_INPUTS:
            raise UcapError(f"unknown text input {self.text!r}; choose from {', '.join(TEXT_INPUTS)}")
        if self.action_encoding not in ACTION_ENCODINGS:
            raise UcapError(f"unknown action encoding {self.action_encoding!r}; choose from "
                            f"{', '.join(ACTION_ENCODINGS)}")
        if self.route not in ROUTES:
            raise UcapError(f"unknown route {self.route!r}; choose from {', '.join(ROUTES)}")
        if self.route != "none" and (self.layout != "stacked" or not self.goal_head):
            raise UcapError("--route needs --layout stacked and the grounding stage (--goal-loss above 0)")
        if self.window and (self.window < 3 or self.conditioning == "example" or self.codec == "raw"):
            raise UcapError("--window needs at least 3 cells, the field or onehot codec, and no example "
                            "conditioning (example frames are whole grids)")
        get_codec(self.codec)
        if (self.codec == "field" or self.goal_head) and self.field_scale != FIELD_SCALE:
            raise UcapError(f"this planner was trained when the field codec and the goal map were scaled by the "
                            f"grid ({self.field_scale:g} cells, not {FIELD_SCALE:g}); its plans on a {self.grid[0]}x"
                            f"{self.grid[1]} grid would be wrong: train it again")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "PlannerConfig":
        d = dict(d)
        unet = dict(d.pop("unet"))
        unet["channel_mult"] = tuple(unet["channel_mult"])
        d.setdefault("field_scale", float(d["grid"][0]))  # saved before the fixed scale: it was the grid's size
        d.setdefault("route_attention", True)  # saved before the route stage dropped its attention
        return cls(grid=tuple(d.pop("grid")), unet=UNetConfig(**unet), edm=EDMConfig(**d.pop("edm")), **d)


class PlannerNet(nn.Module):
    """EDM's raw network ``F(c_in x, c_noise; x0, text, agent)``.

    Inputs are in the codec's representation: ``x_in (B, C, T, X, Y)`` noisy
    planned frames, ``x0 (B, Cc, X, Y)`` the encoded current grid, ``example
    (B, C, E, X, Y)`` encoded example frames; ``text (B, text_dim)``; ``agent``:
    ids ``(B,)`` or action vectors ``(B, 19)``.
    """

    def __init__(self, config: PlannerConfig):
        super().__init__()
        self.config = config
        codec = get_codec(config.codec)
        c, cc, t, e = codec.channels, codec.context_channels, config.horizon, config.example_frames
        example = config.conditioning == "example"
        emb = config.unet.emb_dim
        planes = TEXT_PLANES if config.text == "planes" else 0
        if config.goal_head:  # a grounding stage (ucap.models.grounding) over the encoded current grid (and text planes)
            self.grounding = Grounding(cc + planes, config.text_dim)
            self._register_load_state_dict_pre_hook(_legacy_grounding_keys)
        cc += planes + int(config.goal_head)
        if config.route == "input":  # distances from the grid and the goal map, one more input plane
            self.route = RouteStage(cc, attention=config.route_attention)
            cc += 1
        if config.layout == "time":
            cin, cout = c + cc + int(example), c
        else:
            cin, cout = t * c + cc + (e * c if example else 0), t * c
        self.unet = UNet3D(in_channels=cin, out_channels=cout, config=config.unet, temporal=config.layout == "time")
        self.goal_logits: torch.Tensor | None = None  # (B, X, Y) of the last forward, for the auxiliary loss
        self.route_pred: torch.Tensor | None = None  # (B, X, Y) of the last forward, for the route loss
        if config.route == "head":
            self.route = nn.Conv2d(self.unet.out.in_channels, 1, 3, padding=1)
        self.noise_mlp = nn.Sequential(nn.Linear(emb, emb), nn.SiLU(), nn.Linear(emb, emb))
        self.text = nn.Linear(config.text_dim, emb)
        if planes:
            self.text_norm = nn.LayerNorm(config.text_dim)
            self.text_planes = nn.Linear(config.text_dim, planes)
        if config.conditioning == "agent-id":
            self.agent = nn.Embedding(config.num_agent_ids, emb)
        elif config.conditioning == "action-space" and config.action_encoding == "primitives":
            self.agent = PrimitiveSetEncoder(emb)
        elif config.conditioning == "action-space":
            self.agent = nn.Linear(NUM_PRIMITIVES, emb)

    def prepare(self, *, x0: torch.Tensor, text: torch.Tensor, agent: torch.Tensor | None = None,
                example: torch.Tensor | None = None, scene: torch.Tensor | None = None,
                origin: torch.Tensor | None = None) -> dict:
        """What :meth:`forward` computes from the conditioning alone (the grounding and route maps, the text
        and agent embeddings), as the keyword arguments of ``forward(..., prepared=)``: a sampler calls the
        network at every noise level with the same conditioning, so it is computed once per plan. With a
        window, ``x0`` is the encoded window, ``scene`` the whole encoded grid (what the grounding and route
        stages read) and ``origin (B, 2)`` the window's corner in it."""
        if self.config.text == "planes":
            text = self.text_norm(text)
            planes = self.text_planes(text)[:, :, None, None]
            x0 = torch.cat([x0, planes.expand(-1, -1, *x0.shape[-2:])], dim=1)
            if scene is not None:
                scene = torch.cat([scene, planes.expand(-1, -1, *scene.shape[-2:])], dim=1)
        x0 = torch.cat([x0, self._maps(x0 if scene is None else scene, text, origin)], dim=1)
        agent_emb = self.agent(agent) if self.config.conditioning in ("agent-id", "action-space") else None
        return {"prepared": Prepared(x0, self.text(text), agent_emb, example)}

    def forward(self, x_in: torch.Tensor, c_noise: torch.Tensor, *, prepared: "Prepared | None" = None,
                **cond) -> torch.Tensor:
        """``cond`` are :meth:`prepare`'s arguments, or ``prepared`` what it returned for them."""
        p = prepared if prepared is not None else self.prepare(**cond)["prepared"]
        x0, example = p.x0, p.example
        emb = self.noise_mlp(noise_embedding(c_noise, self.config.unet.emb_dim)) + p.text
        if p.agent is not None:
            emb = emb + p.agent
        emb = F.silu(emb)
        b, c, horizon = x_in.shape[:3]
        if self.config.layout == "stacked":  # (B, T*C [+ Cc + E*C], 1, X, Y): a 2D U-Net
            parts = [x_in.flatten(1, 2), x0]
            if self.config.conditioning == "example":
                parts.append(example.flatten(1, 2))
            out = self.unet(torch.cat(parts, dim=1)[:, :, None], emb)[:, :, 0]
            if self.config.route == "head":
                self.route_pred = self.route(self.unet.last_features[:, :, 0])[:, 0]
            return out.reshape(b, c, horizon, *out.shape[-2:])
        h = torch.cat([x_in, x0[:, :, None].expand(-1, -1, horizon, -1, -1)], dim=1)
        if self.config.conditioning == "example":
            frames = example.shape[2]
            ex = torch.cat([example, x0[:, :, None].expand(-1, -1, frames, -1, -1)], dim=1)
            flag = torch.zeros_like(h[:, :1]), torch.ones_like(ex[:, :1])
            h = torch.cat([torch.cat([ex, flag[1]], dim=1), torch.cat([h, flag[0]], dim=1)], dim=2)
        out = self.unet(h, emb)
        return out[:, :, -horizon:]


    def _maps(self, cells: torch.Tensor, text: torch.Tensor, origin: torch.Tensor | None) -> torch.Tensor:
        """The grounding stage's goal map and the route stage's distances over the encoded grid ``cells``,
        ``(B, 0..2, X, Y)``, cropped to the window at ``origin`` when there is one."""
        maps, outside = [], []
        if self.config.goal_head:
            self.goal_logits = self.grounding(cells, text)
            maps.append(heat_plane(self.goal_logits, PLANNER_HEAT_PEAK))
            outside.append(torch.zeros_like(maps[-1][:, 0, 0, 0]))
        if self.config.route == "input":
            self.route_pred = self.route(torch.cat([cells, *maps], dim=1))
            maps.append(self.route_pred[:, None])
            outside.append(self.route_pred.flatten(1).amax(1))  # beyond the grid: as far as its farthest cell
        if not maps:
            return cells[:, :0]
        maps = torch.cat(maps, dim=1)
        if origin is None:
            return maps
        return crop_maps(maps, origin, self.config.window, torch.stack(outside, dim=1).detach())


@dataclass(frozen=True)
class Prepared:
    """The conditioning of one batch of plans as the network consumes it (:meth:`PlannerNet.prepare`)."""

    x0: torch.Tensor  # the encoded current grid (or window) with its text, goal and route planes
    text: torch.Tensor  # (B, emb) the instruction's embedding
    agent: torch.Tensor | None  # (B, emb) the agent's, for agent-id and action-space conditioning
    example: torch.Tensor | None  # the example trajectory, for example conditioning

    def repeated(self, times: int) -> "Prepared":
        """The same conditioning for ``times`` copies of the batch, tiled as ``Tensor.repeat`` tiles the noisy
        frames (training draws several noise levels per window: ``--noise-draws``)."""
        def tile(t):
            return None if t is None else t.repeat(times, *(1,) * (t.dim() - 1))
        return Prepared(tile(self.x0), tile(self.text), tile(self.agent), tile(self.example))


class PrimitiveSetEncoder(nn.Module):
    """Legal-action vectors ``(B, 19)`` -> ``(B, emb)``: the mean over the legal primitives of an MLP of
    what each does (DeepSets), then a linear layer."""

    def __init__(self, emb: int, width: int = 64):
        super().__init__()
        self.register_buffer("features", torch.from_numpy(primitive_features()), persistent=False)
        self.each = nn.Sequential(nn.Linear(self.features.shape[1], width), nn.SiLU(), nn.Linear(width, width))
        self.out = nn.Linear(width, emb)

    def forward(self, legal: torch.Tensor) -> torch.Tensor:
        legal = legal.float()
        pooled = legal @ self.each(self.features) / legal.sum(1, keepdim=True).clamp(min=1)
        return self.out(F.silu(pooled))


def _legacy_grounding_keys(state_dict, prefix, *args):
    """Checkpoints saved before the grounding stage became :class:`ucap.models.grounding.Grounding`."""
    for old, new in (("ground_cells.", "grounding.cells."), ("ground_text.", "grounding.text."),
                     ("ground_out.", "grounding.out.")):
        for key in [k for k in state_dict if k.startswith(prefix + old)]:
            state_dict[prefix + new + key[len(prefix + old):]] = state_dict.pop(key)


def build_denoiser(config: PlannerConfig) -> EDMPrecond:
    return EDMPrecond(PlannerNet(config), sigma_data=config.edm.sigma_data)


def build_loss(config: PlannerConfig) -> EDMLoss:
    return EDMLoss(P_mean=config.edm.P_mean, P_std=config.edm.P_std, sigma_data=config.edm.sigma_data)


def agent_condition(config: PlannerConfig, agents) -> torch.Tensor | None:
    """The agent input of the network for a batch of agents (ids or embodiments)."""
    embodiments = [get_embodiment(int(a) if isinstance(a, (np.integer, int)) else a) for a in agents]
    if config.conditioning == "agent-id":
        ids = [e.id for e in embodiments]
        if max(ids) >= config.num_agent_ids:
            raise UcapError(f"agent id {max(ids)} exceeds the planner's agent-id table ({config.num_agent_ids} rows: "
                            "the built-in agents and older user agents); use --conditioning action-space for a "
                            "new agent")
        return torch.tensor(ids, dtype=torch.long)
    if config.conditioning == "action-space":
        return torch.from_numpy(np.stack([e.action_vector() for e in embodiments]))
    return None


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
