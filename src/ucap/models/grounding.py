"""The grounding stage: where the instruction's object is, as a map over the grid's cells.

Shared by every method that learns from expert GoTo episodes (the planner and
the IL policies). Cell features are multiplied by instruction features, so a
cell scores high when its object matches the words; the softmax over cells
enters the network as one more input plane. It is trained by cross-entropy
against the cell the expert faced at the end of the episode (the object it
went to, :meth:`ucap.data.store.Dataset.final_front_cells`). Without it the
networks fail the same way: they walk confidently to another object.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ucap.core.grid import MAX_COLOR, MAX_OBJECT


class Grounding(nn.Module):
    """``(cell features (B, C, X, Y), instruction (B, D))`` -> goal logits ``(B, X, Y)`` (the planner's,
    over its encoded grid and each cell's 3x3 neighbourhood)."""

    def __init__(self, cell_channels: int, text_dim: int, width: int = 32):
        super().__init__()
        self.cells = nn.Sequential(nn.Conv2d(cell_channels, width, 3, padding=1), nn.SiLU(),
                                   nn.Conv2d(width, width, 1))
        self.text = nn.Linear(text_dim, width)
        self.out = nn.Conv2d(width, 1, 1)

    def forward(self, cells: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
        h = self.cells(cells) * self.text(text)[:, :, None, None]  # a per-cell match score
        return self.out(F.silu(h))[:, 0]


class CellGrounding(nn.Module):
    """``(uint8 grids (B, X, Y, 3), instruction (B, D))`` -> goal logits ``(B, X, Y)``: a learned vector per
    (object type, colour) pair, dotted with the instruction's projection. A pair, not a sum of type and
    colour, so "red ball" can score above "red key" and "blue ball"; two operations, so it costs the
    IL policies almost nothing (an MLP over the cells took as long as their trunk on this CPU)."""

    def __init__(self, text_dim: int, width: int = 32):
        super().__init__()
        self.pairs = nn.Embedding((MAX_OBJECT + 1) * (MAX_COLOR + 1), width)
        self.text = nn.Linear(text_dim, width)

    def forward(self, frames: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
        kinds = frames[..., 0].long().clamp(0, MAX_OBJECT)
        colors = frames[..., 1].long().clamp(0, MAX_COLOR)
        cells = self.pairs(kinds * (MAX_COLOR + 1) + colors)                    # (B, X, Y, width)
        return torch.einsum("bxyw,bw->bxy", cells, self.text(text))


def heat_plane(logits: torch.Tensor, peak: float | None = None) -> torch.Tensor:
    """The goal map as an input plane ``(B, 1, X, Y)``: the softmax over cells times ``peak``, its value
    where the map is sure of one cell. ``None``: the grid's cells / 4 (about 1 per cell on a 4-object grid;
    the IL policies'). The planner passes :data:`PLANNER_HEAT_PEAK` on every grid."""
    heat = logits.flatten(1).softmax(1).view_as(logits)
    return heat[:, None] * (peak if peak is not None else heat.shape[-1] * heat.shape[-2] / 4)


#: The planner's goal-map peak: its 8x8 value (64 / 4). Scaled by the grid, a sure map peaked at 90 in the
#: 19x19 maze, 5.6x what 8x8 weights warm-started there had learned to read.
PLANNER_HEAT_PEAK = 16.0


def grounding_loss(logits: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
    """Cross-entropy of goal logits ``(B, X, Y)`` against flat goal cells ``(B,)`` (-1: none)."""
    return F.cross_entropy(logits.float().flatten(1), goals.to(logits.device), ignore_index=-1)
