"""A conditional 3D U-Net over short sequences of grid frames.

Tensors are ``(B, C, T, X, Y)``: channels, time (frames), and the two grid
axes. Convolutions are spatial only (kernel ``1 x 3 x 3``); information moves
across time through temporal self-attention (with rotary position
embeddings), and across the grid through spatial self-attention and the
down/up-sampling path. A conditioning embedding ``emb`` (noise level +
instruction + agent, built by the planner) is added inside every residual
block, as in the reference (the authors' code).

Odd grid sizes (the 19x19 maze) are padded up to a multiple of the total
down-sampling factor and cropped back at the end.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.attention import SDPBackend, sdpa_kernel


@dataclass(frozen=True)
class UNetConfig:
    """Widths and depth. ``channels * mult[i]`` channels at level ``i``."""

    channels: int = 32
    channel_mult: tuple[int, ...] = (2, 2)
    num_res_blocks: int = 1
    attention: bool = True
    attention_from_level: int = 0  # levels below this (the finest ones) skip attention
    heads: int = 4
    emb_dim: int = 256
    groups: int = 8
    scale_shift: bool = False  # conditioning scales and shifts features (FiLM) instead of only adding a bias


class FrameConv(nn.Conv2d):
    """A 2D convolution applied to every frame of ``(B, C, T, X, Y)``: a 3D convolution with a
    ``1 x k x k`` kernel, computed as 2D (about 1.7x faster on CPUs in bf16)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, t, h, w = x.shape
        y = super().forward(x.transpose(1, 2).reshape(b * t, c, h, w))
        return y.reshape(b, t, *y.shape[1:]).transpose(1, 2)


class ResBlock(nn.Module):
    def __init__(self, cin: int, cout: int, emb_dim: int, groups: int, scale_shift: bool = False):
        super().__init__()
        self.scale_shift = scale_shift
        self.norm1 = nn.GroupNorm(min(groups, cin), cin)
        self.conv1 = FrameConv(cin, cout, 3, padding=1)
        self.emb = nn.Linear(emb_dim, 2 * cout if scale_shift else cout)
        self.norm2 = nn.GroupNorm(min(groups, cout), cout)
        self.conv2 = FrameConv(cout, cout, 3, padding=1)
        self.skip = FrameConv(cin, cout, 1) if cin != cout else nn.Identity()

    def forward(self, x: torch.Tensor, emb: torch.Tensor) -> torch.Tensor:
        h = self.conv1(F.silu(self.norm1(x)))
        e = self.emb(emb)[:, :, None, None, None]
        if self.scale_shift:  # FiLM on the normalised features
            scale, shift = e.chunk(2, dim=1)
            h = self.norm2(h) * (1 + scale) + shift
        else:  # conditioning added to every block (the reference)
            h = self.norm2(h + e)
        h = self.conv2(F.silu(h))
        return self.skip(x) + h


def _rotary(x: torch.Tensor) -> torch.Tensor:
    """Rotary position embedding over the sequence axis (-2) of ``(..., T, D)``."""
    t, d = x.shape[-2], x.shape[-1]
    half = d // 2
    freqs = 1.0 / (10000 ** (torch.arange(half, device=x.device, dtype=torch.float32) / half))
    angles = torch.arange(t, device=x.device, dtype=torch.float32)[:, None] * freqs[None]
    cos, sin = angles.cos().to(x.dtype), angles.sin().to(x.dtype)
    x1, x2 = x[..., :half], x[..., half:2 * half]
    rotated = torch.cat([x1 * cos - x2 * sin, x1 * sin + x2 * cos], dim=-1)
    return torch.cat([rotated, x[..., 2 * half:]], dim=-1) if d % 2 else rotated


def attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Scaled dot-product attention. Training in bf16 on a CPU takes PyTorch's plain (math) kernel: the fused
    flash kernel's backward is 2.6-5.8x slower there at these few tokens (benchmarks/roofline.py); inference
    and fp32 keep the fused kernel, faster without a backward."""
    if q.device.type == "cpu" and q.dtype == torch.bfloat16 and torch.is_grad_enabled():
        with sdpa_kernel(SDPBackend.MATH):
            return F.scaled_dot_product_attention(q, k, v)
    return F.scaled_dot_product_attention(q, k, v)


class Attention(nn.Module):
    """Multi-head self-attention over either the grid cells of each frame or the frames of each cell."""

    def __init__(self, channels: int, heads: int, groups: int, axis: str):
        super().__init__()
        assert axis in ("space", "time")
        self.axis, self.heads = axis, heads
        self.norm = nn.GroupNorm(min(groups, channels), channels)
        self.qkv = nn.Linear(channels, 3 * channels)
        self.out = nn.Linear(channels, channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, t, h, w = x.shape
        y = self.norm(x)
        if self.axis == "space":
            tokens = y.permute(0, 2, 3, 4, 1).reshape(b * t, h * w, c)
        else:
            tokens = y.permute(0, 3, 4, 2, 1).reshape(b * h * w, t, c)
        q, k, v = self.qkv(tokens).reshape(tokens.shape[0], tokens.shape[1], 3, self.heads, c // self.heads) \
            .permute(2, 0, 3, 1, 4)
        if self.axis == "time":
            q, k = _rotary(q), _rotary(k)
        out = attention(q, k, v).transpose(1, 2).reshape(tokens.shape)
        out = self.out(out)
        if self.axis == "space":
            out = out.reshape(b, t, h, w, c).permute(0, 4, 1, 2, 3)
        else:
            out = out.reshape(b, h, w, t, c).permute(0, 4, 3, 1, 2)
        return x + out


class AttentionBlock(nn.Module):
    def __init__(self, channels: int, heads: int, groups: int, temporal: bool = True):
        super().__init__()
        self.spatial = Attention(channels, heads, groups, "space")
        self.temporal = Attention(channels, heads, groups, "time") if temporal else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.temporal(self.spatial(x))


class UNet3D(nn.Module):
    """``forward(x, emb)``: ``x (B, in_channels, T, X, Y)`` -> ``(B, out_channels, T, X, Y)``.

    ``temporal=False`` drops temporal attention (for single-frame inputs: the stacked layout)."""

    def __init__(self, in_channels: int, out_channels: int, config: UNetConfig, temporal: bool = True):
        super().__init__()
        self.config = config
        widths = [config.channels * m for m in config.channel_mult]
        self.factor = 2 ** (len(widths) - 1)
        self.inp = FrameConv(in_channels, config.channels, 3, padding=1)

        def stage(cin, cout, blocks, level):
            layers = nn.ModuleList()
            for i in range(blocks):
                layers.append(ResBlock(cin if i == 0 else cout, cout, config.emb_dim, config.groups, config.scale_shift))
            wanted = config.attention and level >= config.attention_from_level
            attn = AttentionBlock(cout, config.heads, config.groups, temporal) if wanted else nn.Identity()
            return layers, attn

        self.down, self.down_attn, self.downsample = nn.ModuleList(), nn.ModuleList(), nn.ModuleList()
        cin = config.channels
        for i, width in enumerate(widths):
            blocks, attn = stage(cin, width, config.num_res_blocks, i)
            self.down.append(blocks)
            self.down_attn.append(attn)
            last = i == len(widths) - 1
            self.downsample.append(nn.Identity() if last else
                                   FrameConv(width, width, 3, stride=2, padding=1))
            cin = width
        self.mid1 = ResBlock(cin, cin, config.emb_dim, config.groups, config.scale_shift)
        self.mid_attn = AttentionBlock(cin, config.heads, config.groups, temporal) if config.attention else nn.Identity()
        self.mid2 = ResBlock(cin, cin, config.emb_dim, config.groups, config.scale_shift)
        self.up, self.up_attn, self.upsample = nn.ModuleList(), nn.ModuleList(), nn.ModuleList()
        for i, width in reversed(list(enumerate(widths))):
            blocks, attn = stage(cin + width, width, config.num_res_blocks + 1, i)
            self.up.append(blocks)
            self.up_attn.append(attn)
            self.upsample.append(nn.Identity() if i == 0 else nn.Sequential(
                nn.Upsample(scale_factor=(1, 2, 2), mode="nearest"),
                FrameConv(width, widths[i - 1], 3, padding=1)))
            cin = width if i == 0 else widths[i - 1]
        self.out_norm = nn.GroupNorm(min(config.groups, cin), cin)
        self.out = FrameConv(cin, out_channels, 3, padding=1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, x: torch.Tensor, emb: torch.Tensor) -> torch.Tensor:
        size = x.shape[-2:]
        pad = [(-s) % self.factor for s in size]
        if any(pad):
            x = F.pad(x, (0, pad[1], 0, pad[0]), value=-1.0)  # -1 = an "unseen" cell after normalisation
        h = self.inp(x)
        skips = []
        for blocks, attn, down in zip(self.down, self.down_attn, self.downsample):
            for block in blocks:
                h = block(h, emb)
            h = attn(h)
            skips.append(h)
            h = down(h)
        h = self.mid2(self.mid_attn(self.mid1(h, emb)), emb)
        for blocks, attn, up in zip(self.up, self.up_attn, self.upsample):
            h = torch.cat([h, skips.pop()], dim=1)
            for block in blocks:
                h = block(h, emb)
            h = attn(h)
            h = up(h)
        h = F.silu(self.out_norm(h))
        self.last_features = h[..., :size[0], :size[1]]  # read by heads beside the output (the route head)
        return self.out(h)[..., :size[0], :size[1]]


def noise_embedding(c_noise: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal features of the (log) noise level, ``(B,) -> (B, dim)``."""
    half = dim // 2
    freqs = torch.exp(torch.linspace(0.0, math.log(1000.0), half, device=c_noise.device))  # 1 .. 1000
    angles = c_noise.float()[:, None] * freqs[None]
    return torch.cat([angles.sin(), angles.cos()], dim=1)
