"""The route head: the planner also learns how far each cell is from the instruction's object.

In the 19x19 maze a plan of three frames has to start down the right corridor
and through the right door, tens of cells from the target. Learned from the
denoising loss alone, the planner's steps go toward and away from the target
about equally often (docs/experiments/maze.md). The route head is one
more output of the U-Net's last features: for every cell, the number of moves
(through free cells; a closed door counts as free, the agent opens it) to the
object the episode ends facing. Its targets come from the layout during
training only; at inference nothing reads them, the head only shapes the
features the denoiser plans with. It is a dense lesson in routing, where the
denoising loss gives one agent cell per frame.
"""

from __future__ import annotations

from collections import deque
from dataclasses import replace
from functools import lru_cache

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ucap.core.grid import DOOR, FREE_OBJECTS
from ucap.models.planner.unet import UNet3D, UNetConfig

#: How the planner learns routes: ``head`` = an output of the U-Net's last features (a lesson that shapes
#: them, read by nothing); ``input`` = a small route stage before the U-Net whose map is one of its input planes.
ROUTES = ("none", "head", "input")
#: Distances are regressed as ``moves / ROUTE_SCALE`` (the maze's longest routes are about 70 moves).
ROUTE_SCALE = 16.0
_PASSABLE = np.zeros(256, dtype=bool)
_PASSABLE[[*FREE_OBJECTS, DOOR]] = True


def free_distances(grid: np.ndarray, goal: int) -> np.ndarray:
    """``(X, Y)`` int16 moves from each cell to the flat ``goal`` cell (``x * Y + y``) through passable cells
    (free cells and doors; the goal is 0, its passable neighbours 1); -1 where blocked or unreachable.
    Read-only: the same layout and goal give the same (cached) array."""
    passable = _PASSABLE[grid[..., 0]]
    return _distances(passable.tobytes(), passable.shape, int(goal))


@lru_cache(maxsize=1 << 15)
def _distances(passable: bytes, shape: tuple[int, int], goal: int) -> np.ndarray:
    """Breadth-first search from ``goal``, once per layout and goal: training asks again for every step of
    every episode at every epoch, and the agent moving keeps the passable cells (the agent's is one of them)."""
    width, height = shape
    dist = np.full((width, height), -1, dtype=np.int16)
    if goal >= 0:
        free = np.frombuffer(passable, dtype=bool).reshape(shape)
        gx, gy = divmod(goal, height)
        dist[gx, gy] = 0
        queue = deque([(gx, gy)])
        while queue:
            x, y = queue.popleft()
            for nx, ny in ((x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)):
                if 0 <= nx < width and 0 <= ny < height and dist[nx, ny] < 0 and free[nx, ny]:
                    dist[nx, ny] = dist[x, y] + 1
                    queue.append((nx, ny))
    dist.flags.writeable = False
    return dist


def route_targets(grids: np.ndarray, goals: np.ndarray) -> torch.Tensor:
    """Distance maps ``(B, X, Y)`` float for uint8 grids ``(B, X, Y, 3)`` and flat goal cells ``(B,)``."""
    return torch.from_numpy(np.stack([free_distances(g, int(c)) for g, c in zip(grids, goals)])).float()


def route_loss(pred: torch.Tensor, dist: torch.Tensor) -> torch.Tensor:
    """Smooth L1 between predicted ``(B, X, Y)`` and true distances (in moves), over the reachable cells."""
    dist = dist.to(pred.device)
    reachable = dist >= 0
    if not reachable.any():
        return pred.sum() * 0.0
    return F.smooth_l1_loss(pred.float()[reachable], dist[reachable] / ROUTE_SCALE)


def descent_accuracy(pred: torch.Tensor, dist: torch.Tensor) -> float:
    """How often the neighbour a predicted map ``(B, X, Y)`` rates closest is one move nearer the goal by
    the true distances, over the reachable cells other than the goal: does the map point the right way."""
    cells = dist > 0
    return float(descends(pred, dist)[cells].float().mean()) if cells.any() else float("nan")


def descends(pred: torch.Tensor, dist: torch.Tensor) -> torch.Tensor:
    """``(B, X, Y)`` bool: at each cell, the neighbour the predicted map rates closest is one move nearer the
    goal by the true distances ``dist`` (-1 where blocked)."""
    pred, dist = pred.float().cpu(), dist.float()
    far = torch.finfo(pred.dtype).max
    padded_pred, padded_dist = F.pad(pred, (1, 1, 1, 1), value=far), F.pad(dist, (1, 1, 1, 1), value=-1)

    def neighbours(t):
        return torch.stack([t[:, 2:, 1:-1], t[:, :-2, 1:-1], t[:, 1:-1, 2:], t[:, 1:-1, :-2]], -1)

    near, true = neighbours(padded_pred), neighbours(padded_dist)
    near = torch.where(true < 0, torch.full_like(near, far), near)
    return true.gather(-1, near.argmin(-1, keepdim=True))[..., 0] == dist - 1


#: The route stage's network: a U-Net a quarter of the planner's width (about 0.2M parameters), plain
#: convolutions. Without attention it learns routes better on validation layouts and trains 1.35x faster
#: (benchmarks/route_stage.py; docs/experiments/maze.md).
ROUTE_UNET = UNetConfig(channels=16, channel_mult=(2, 2), num_res_blocks=1, heads=2, emb_dim=32, groups=4,
                        attention=False)


class RouteStage(nn.Module):
    """``(encoded current grid with the goal map (B, C, X, Y))`` -> distances ``(B, X, Y)`` in
    ``ROUTE_SCALE`` units: a small unconditioned U-Net, whose map enters the planner's U-Net as an input plane.
    ``attention``: the stage of runs saved before :data:`ROUTE_UNET` dropped it (attention at its coarse
    level)."""

    def __init__(self, cell_channels: int, config: UNetConfig = ROUTE_UNET, attention: bool = False):
        super().__init__()
        if attention:
            config = replace(config, attention=True, attention_from_level=1)
        self.unet = UNet3D(cell_channels, 1, config, temporal=False)
        self.emb = nn.Parameter(torch.zeros(1, config.emb_dim))

    def forward(self, cells: torch.Tensor) -> torch.Tensor:
        return self.unet(cells[:, :, None], self.emb.expand(len(cells), -1))[:, 0, 0]
