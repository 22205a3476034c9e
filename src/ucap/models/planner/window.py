"""The planning window: plans drawn in a square of cells around the agent, not over the whole grid.

In the 19x19 maze the field codec writes the agent's next pose into all 400
cells, so the step the agent should take, decided by a few cells around it,
has to travel across the whole grid through the U-Net; a plan of three
frames never leaves a 7x7 neighbourhood anyway. With a window the U-Net sees
and generates only ``W x W`` cells centred on the agent (outside the grid:
walls), as on an 8x8 level, and the planned window is pasted back into the
current grid. What lies beyond the window, where the instruction's object is
and which door leads there, comes from the grounding and route stages, which
still read the whole grid and whose maps are cropped with the same window.
The denoiser's part of a window step costs about what an 8x8 step does,
whatever the grid's size; a route stage (``--route input``) over the whole
19x19 grid costs about as much again (docs/performance.md; ``--noise-draws``
shares it between several noise levels of each window).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from ucap.core.grid import AGENT, COLOR_TO_IDX, WALL

#: An outside cell: a grey wall, as minigrid encodes the border.
OUTSIDE = np.array([WALL, COLOR_TO_IDX["grey"], 0], dtype=np.uint8)


def origins(current: np.ndarray, size: int) -> np.ndarray:
    """``(B, 2)`` int top-left corners of the windows of current grids ``(B, X, Y, 3)``: the agent at
    ``(size // 2, size // 2)`` of its window."""
    agent = np.asarray(current)[..., 0] == AGENT
    flat = agent.reshape(len(agent), -1).argmax(1)
    return np.stack(np.divmod(flat, agent.shape[2]), axis=1) - size // 2


def crop(frames: np.ndarray, origin: np.ndarray, size: int) -> np.ndarray:
    """Windows of grids ``(B, ..., X, Y, 3)`` at ``origin (B, 2)``: ``(B, ..., size, size, 3)``."""
    frames = np.asarray(frames)
    out = np.broadcast_to(OUTSIDE, (*frames.shape[:-3], size, size, 3)).copy()
    width, height = frames.shape[-3:-1]
    for i, (x0, y0) in enumerate(np.asarray(origin).tolist()):
        xs, ys = slice(max(x0, 0), min(x0 + size, width)), slice(max(y0, 0), min(y0 + size, height))
        out[i, ..., xs.start - x0:xs.stop - x0, ys.start - y0:ys.stop - y0, :] = frames[i, ..., xs, ys, :]
    return out


def paste(windows: np.ndarray, current: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Planned windows ``(B, T, W, W, 3)`` back into the current grids ``(B, X, Y, 3)``: ``(B, T, X, Y, 3)``
    (the window holds the agent's old and new cells, so outside it nothing changes)."""
    size = windows.shape[-2]
    width, height = current.shape[1:3]
    out = np.repeat(np.asarray(current)[:, None], windows.shape[1], axis=1)
    for i, (x0, y0) in enumerate(np.asarray(origin).tolist()):
        xs, ys = slice(max(x0, 0), min(x0 + size, width)), slice(max(y0, 0), min(y0 + size, height))
        out[i, :, xs, ys] = windows[i, :, xs.start - x0:xs.stop - x0, ys.start - y0:ys.stop - y0]
    return out


def crop_maps(maps: torch.Tensor, origin: torch.Tensor, size: int, outside: torch.Tensor) -> torch.Tensor:
    """Windows ``(B, C, size, size)`` of maps ``(B, C, X, Y)`` at ``origin (B, 2)``; ``outside (B, C)`` fills
    the cells beyond the grid (differentiable: gradients reach the stages that drew the maps)."""
    b, c = maps.shape[:2]
    padded = F.pad(maps, (size, size, size, size))
    inside = F.pad(torch.ones_like(maps[:, :1]), (size, size, size, size))
    padded = padded + (1 - inside) * outside[:, :, None, None]
    steps = torch.arange(size, device=maps.device)
    rows = (origin[:, 0, None] + size + steps)[:, None, :, None].expand(b, c, size, padded.shape[-1])
    picked = padded.gather(2, rows)
    cols = (origin[:, 1, None] + size + steps)[:, None, None, :].expand(b, c, size, size)
    return picked.gather(3, cols)
