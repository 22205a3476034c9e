"""The planner: EDM denoiser of the next frames given the current frame, the instruction and the agent.

::

    x0 (current grid) ──┐
    instruction ── text encoder (cached) ── linear ──┐
    agent ── id embedding | action-space vector ──── + ── emb ──> 3D U-Net ──> F
    sigma ── c_noise ── sinusoids ── MLP ────────────┘        ^
    noisy future frames x1..x3 (c_in scaled) ++ x0 on channels ┘
    [example trajectory frames prepended along time, for "example"]

Frames are normalised as ``(x - 5) / 5`` (REFERENCE.md section 6) and laid
out ``(B, 3, T, X, Y)``: the three channels are object, colour and state.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ucap.embodiments import NUM_PRIMITIVES, get_embodiment
from ucap.errors import UcapError
from ucap.planner.edm import EDMConfig, EDMLoss, EDMPrecond
from ucap.planner.unet import UNet3D, UNetConfig, noise_embedding

CONDITIONINGS = ("none", "agent-id", "action-space", "example")
#: Network sizes: ``reference`` is the paper's (~6M parameters), ``default`` is sized for CPUs.
UNET_PRESETS = {
    "reference": UNetConfig(channels=64, channel_mult=(2, 2), num_res_blocks=2, heads=4, emb_dim=256),
    # Attention only at the coarse level: at 8x8 it cost 3.5x the training time (benchmarks/bench_planner.py).
    "default": UNetConfig(channels=32, channel_mult=(2, 2), num_res_blocks=1, heads=4, emb_dim=128,
                          attention_from_level=1),
    "tiny": UNetConfig(channels=8, channel_mult=(1, 2), num_res_blocks=1, heads=2, emb_dim=32, groups=4),
}


def normalize(frames: torch.Tensor | np.ndarray) -> torch.Tensor:
    """uint8 grids ``(..., T, X, Y, 3)`` -> float ``(..., 3, T, X, Y)`` in about [-1, 1]."""
    x = torch.as_tensor(frames).float()
    x = (x - 5.0) / 5.0
    return x.movedim(-1, -4)


def denormalize(x: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`normalize`, rounded to the nearest valid code: ``(..., 3, T, X, Y) -> uint8 (..., T, X, Y, 3)``."""
    codes = torch.round(x * 5.0 + 5.0).clamp(0, 255).to(torch.uint8)
    return codes.movedim(-4, -1)


@dataclass(frozen=True)
class PlannerConfig:
    grid: tuple[int, int]
    conditioning: str = "action-space"
    text_dim: int = 384
    unet: UNetConfig = field(default_factory=lambda: UNET_PRESETS["default"])
    horizon: int = 3
    example_frames: int = 10
    num_agent_ids: int = 32
    edm: EDMConfig = field(default_factory=EDMConfig)

    def __post_init__(self):
        if self.conditioning not in CONDITIONINGS:
            raise UcapError(f"unknown conditioning {self.conditioning!r}; choose from {', '.join(CONDITIONINGS)}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "PlannerConfig":
        d = dict(d)
        unet = dict(d.pop("unet"))
        unet["channel_mult"] = tuple(unet["channel_mult"])
        return cls(grid=tuple(d.pop("grid")), unet=UNetConfig(**unet), edm=EDMConfig(**d.pop("edm")), **d)


class PlannerNet(nn.Module):
    """EDM's raw network ``F(c_in x, c_noise; x0, text, agent)``."""

    def __init__(self, config: PlannerConfig):
        super().__init__()
        self.config = config
        emb = config.unet.emb_dim
        example = config.conditioning == "example"
        self.unet = UNet3D(in_channels=6 + int(example), out_channels=3, config=config.unet)
        self.noise_mlp = nn.Sequential(nn.Linear(emb, emb), nn.SiLU(), nn.Linear(emb, emb))
        self.text = nn.Linear(config.text_dim, emb)
        if config.conditioning == "agent-id":
            self.agent = nn.Embedding(config.num_agent_ids, emb)
        elif config.conditioning == "action-space":
            self.agent = nn.Linear(NUM_PRIMITIVES, emb)

    def forward(self, x_in: torch.Tensor, c_noise: torch.Tensor, *, x0: torch.Tensor, text: torch.Tensor,
                agent: torch.Tensor | None = None, example: torch.Tensor | None = None) -> torch.Tensor:
        """``x_in (B, 3, T, X, Y)``, ``x0 (B, 3, X, Y)``, ``text (B, text_dim)``; ``agent``: ids
        ``(B,)`` or action vectors ``(B, 19)``; ``example (B, 3, E, X, Y)`` normalised."""
        emb = self.noise_mlp(noise_embedding(c_noise, self.config.unet.emb_dim)) + self.text(text)
        if self.config.conditioning in ("agent-id", "action-space"):
            emb = emb + self.agent(agent)
        emb = F.silu(emb)
        horizon = x_in.shape[2]
        h = torch.cat([x_in, x0[:, :, None].expand(-1, -1, horizon, -1, -1)], dim=1)
        if self.config.conditioning == "example":
            frames = example.shape[2]
            ex = torch.cat([example, x0[:, :, None].expand(-1, -1, frames, -1, -1)], dim=1)
            flag = torch.zeros_like(h[:, :1]), torch.ones_like(ex[:, :1])
            h = torch.cat([torch.cat([ex, flag[1]], dim=1), torch.cat([h, flag[0]], dim=1)], dim=2)
        out = self.unet(h, emb)
        return out[:, :, -horizon:]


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
            raise UcapError(f"agent id {max(ids)} exceeds the planner's agent-id table ({config.num_agent_ids})")
        return torch.tensor(ids, dtype=torch.long)
    if config.conditioning == "action-space":
        return torch.from_numpy(np.stack([e.action_vector() for e in embodiments]))
    return None


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
