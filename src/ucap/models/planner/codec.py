"""Frame codecs: how grids become the planner's tensors, and how generated tensors become grids.

Three codecs, one interface (``channels`` generated per frame,
``context_channels`` for the current frame, ``encode_target``,
``encode_context``, ``decode``):

* ``raw`` (the reference, the authors' code): every cell's object, colour
  and state codes scaled as ``(x - 5) / 5``; the network generates the whole
  grid and decoding rounds codes. Walls and objects can drift, agents can
  vanish or multiply.
* ``onehot`` and ``field``: in the GoTo levels only the agent's pose and the
  doors' open/closed state can change, so only those are generated, and the
  current grid (one-hot per object, colour and state) is the context.
  Decoding copies the layout from the current grid and places exactly one
  agent on a cell it can stand on, so every decoded plan is a valid grid with
  the real layout. ``onehot`` writes the pose as four sparse planes (argmax
  decoding); ``field`` writes it densely into every cell (offsets to the agent,
  heading as cos/sin), so decoding averages noise over the whole grid.

Both are functions of the frames alone (no environment access), so a codec
works on any dataset and any planner input.
"""

from __future__ import annotations

import numpy as np
import torch

from ucap.core.errors import UcapError
from ucap.core.grid import (
    AGENT,
    DOOR,
    DOOR_CLOSED,
    DOOR_LOCKED,
    DOOR_OPEN,
    ENTERABLE,
    MAX_COLOR,
    MAX_OBJECT,
    denormalize,
    normalize,
)
from ucap.world.frames import under_agent

NUM_OBJECTS, NUM_COLORS = MAX_OBJECT + 1, MAX_COLOR + 1
NUM_STATES = 4  # door states 0..2 and agent directions 0..3


class RawCodec:
    name = "raw"
    channels = 3
    context_channels = 3

    def encode_target(self, frames) -> torch.Tensor:
        """uint8 ``(..., T, X, Y, 3)`` -> float ``(..., 3, T, X, Y)`` in about [-1, 1]."""
        return normalize(np.asarray(frames))

    def encode_context(self, frame) -> torch.Tensor:
        """uint8 ``(B, X, Y, 3)`` -> ``(B, 3, X, Y)``."""
        return self.encode_target(np.asarray(frame)[:, None])[:, :, 0]

    def decode(self, x: torch.Tensor, current: np.ndarray) -> np.ndarray:
        """Rounded, clamped codes: ``(B, 3, T, X, Y) -> uint8 (B, T, X, Y, 3)``."""
        return denormalize(x).numpy()


def _one_hot_context(frame) -> torch.Tensor:
    """uint8 ``(B, X, Y, 3)`` -> one-hot object, colour and state ``(B, 21, X, Y)`` in {0, 1}."""
    f = torch.as_tensor(np.asarray(frame)).long()
    if int(f[..., 0].max()) >= NUM_OBJECTS or int(f[..., 1].max()) >= NUM_COLORS or \
            int(f[..., 2].max()) >= NUM_STATES:
        raise UcapError("the planner got a grid with unknown object/colour/state codes")
    parts = [torch.nn.functional.one_hot(f[..., i], n) for i, n in enumerate((NUM_OBJECTS, NUM_COLORS, NUM_STATES))]
    return torch.cat(parts, dim=-1).float().movedim(-1, 1)


def _open_door_plane(obj: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
    return (obj == DOOR) & (state == DOOR_OPEN)


def _layout_of(current: np.ndarray):
    """The current grid without its agent, which doors can change, and where the agent is."""
    base = current.copy()
    (cx, cy), = np.argwhere(base[..., 0] == AGENT)
    base[cx, cy] = under_agent(base, cx, cy)
    doors = (base[..., 0] == DOOR) & (base[..., 2] != DOOR_LOCKED)  # locked doors never change
    return base, doors, (cx, cy)


def _frame_with(base, doors, door_open, start, pose_scores) -> np.ndarray:
    """The layout with the planned door states and one agent at the best pose it can stand on
    (the agent covers its cell, so a door it stands in is shown as the agent, as the env does).

    ``pose_scores(standable) -> (x, y, d)`` picks the pose among standable cells."""
    frame = base.copy()
    frame[..., 2] = np.where(doors, np.where(door_open, DOOR_OPEN, DOOR_CLOSED), frame[..., 2])
    standable = np.isin(frame[..., 0], ENTERABLE) | doors  # an agent in a doorway means that door is open
    standable[start] = True  # staying put is always possible
    x, y, d = pose_scores(standable)
    frame[x, y] = (AGENT, 0, d)
    return frame


class OneHotCodec:
    """Pose planes: ``+1`` at the agent's cell in the plane of its direction, ``-1`` elsewhere."""

    name = "onehot"
    channels = 5  # 4 pose planes (one per direction) + 1 door-open plane
    context_channels = NUM_OBJECTS + NUM_COLORS + NUM_STATES

    def encode_target(self, frames) -> torch.Tensor:
        """uint8 ``(..., T, X, Y, 3)`` -> ``(..., 5, T, X, Y)`` in {-1, +1}."""
        f = torch.as_tensor(np.asarray(frames)).long()
        obj, state = f[..., 0], f[..., 2]
        agent = obj == AGENT
        pose = torch.stack([agent & (state == d) for d in range(4)], dim=-1)
        door = _open_door_plane(obj, state)[..., None]
        planes = torch.cat([pose, door], dim=-1).float() * 2 - 1
        return planes.movedim(-1, -4)

    def encode_context(self, frame) -> torch.Tensor:
        return _one_hot_context(frame)

    def decode(self, x: torch.Tensor, current: np.ndarray) -> np.ndarray:
        """``(B, 5, T, X, Y)`` + current grids ``(B, X, Y, 3)`` -> valid grids ``(B, T, X, Y, 3)``."""
        x = x.float().numpy()
        out = np.empty((x.shape[0], x.shape[2], *current.shape[1:]), dtype=np.uint8)
        for i in range(x.shape[0]):
            base, doors, start = _layout_of(current[i])
            for k in range(x.shape[2]):
                def best(standable, planes=x[i, :4, k]):
                    d, px, py = np.unravel_index(np.argmax(np.where(standable[None], planes, -np.inf)), planes.shape)
                    return px, py, d
                out[i, k] = _frame_with(base, doors, x[i, 4, k] > 0, start, best)
        return out


#: Cells per unit of the field codec's offsets and coordinates: the 8x8 levels' size, so 8x8 runs are unchanged.
FIELD_SCALE = 8.0


class FieldCodec:
    """Dense pose fields: every cell holds its offset to the agent and the agent's heading.

    Channels per frame: ``(ax - x) / S``, ``(ay - y) / S`` at each cell ``(x, y)``,
    ``cos`` and ``sin`` of the heading everywhere, and the door-open plane. The
    pose is a few numbers written into every cell, so decoding averages the
    noise of ``X * Y`` cells away before rounding to the nearest cell the agent
    can stand on. The context adds the cells' coordinates, ``x / S`` and ``y / S``.

    ``S`` is :data:`FIELD_SCALE` on every grid, not the grid's size: a one-cell
    move is the same step of the signal in the 19x19 maze as on 8x8. Scaled by
    the grid (as it once was) a maze cell was 2.4x smaller against the
    diffusion noise, so a third of the maze plans put the agent two or more
    cells from where it stood, and 8x8 weights warm-started in the maze read
    every offset 2.4x too short (docs/experiments/maze.md, "The maze: diagnosis").
    """

    name = "field"
    channels = 5
    context_channels = NUM_OBJECTS + NUM_COLORS + NUM_STATES + 2

    @staticmethod
    def _coords(shape):
        xs = torch.arange(shape[0], dtype=torch.float32)[:, None].expand(shape)
        ys = torch.arange(shape[1], dtype=torch.float32)[None, :].expand(shape)
        return xs, ys

    def encode_target(self, frames) -> torch.Tensor:
        f = torch.as_tensor(np.asarray(frames)).long()
        grid = f.shape[-3:-1]
        flat = f.reshape(-1, *grid, 3)
        agent = flat[..., 0] == AGENT
        padding = (flat == 0).flatten(1).all(1)  # the empty frames that front-pad example trajectories
        if not bool(((agent.flatten(1).sum(1) == 1) | padding).all()):
            raise UcapError("the field codec needs exactly one agent in every frame")
        idx = agent.flatten(1).float().argmax(1)
        ax, ay = (idx // grid[1]).float(), (idx % grid[1]).float()
        heading = flat.flatten(1, 2)[..., 2].gather(1, idx[:, None].long())[:, 0].float() * (np.pi / 2)
        xs, ys = self._coords(grid)
        dx = (ax[:, None, None] - xs) / FIELD_SCALE
        dy = (ay[:, None, None] - ys) / FIELD_SCALE
        cos = heading.cos()[:, None, None].expand(-1, *grid)
        sin = heading.sin()[:, None, None].expand(-1, *grid)
        door = _open_door_plane(flat[..., 0], flat[..., 2]).float() * 2 - 1
        planes = torch.stack([dx, dy, cos, sin, door], dim=1)
        planes[padding, :4] = 0.0  # no agent: no pose
        return planes.reshape(*f.shape[:-4], f.shape[-4], 5, *grid).movedim(-3, -4)

    def encode_context(self, frame) -> torch.Tensor:
        one_hot = _one_hot_context(frame)
        xs, ys = self._coords(one_hot.shape[-2:])
        coords = torch.stack([xs / FIELD_SCALE, ys / FIELD_SCALE])[None].expand(len(one_hot), -1, -1, -1)
        return torch.cat([one_hot, coords], dim=1)

    def decode(self, x: torch.Tensor, current: np.ndarray) -> np.ndarray:
        """``(B, 5, T, X, Y)`` + current grids ``(B, X, Y, 3)`` -> valid grids ``(B, T, X, Y, 3)``: the pose is
        the mean offset field's point and the mean heading, put on the nearest cell the agent can stand on
        (every frame at once: a batch of candidate plans decodes thousands of frames)."""
        x = x.float().numpy()
        b, _, t, width, height = x.shape
        xs, ys = (c.numpy() for c in self._coords((width, height)))
        layouts = [_layout_of(frame) for frame in current]
        base = np.stack([layout[0] for layout in layouts])
        doors = np.stack([layout[1] for layout in layouts])
        standable = np.isin(base[..., 0], ENTERABLE) | doors  # an agent in a doorway means that door is open
        for i, (_, _, start) in enumerate(layouts):
            standable[(i, *start)] = True  # staying put is always possible
        cells = width * height
        ax = (xs + x[:, 0] * FIELD_SCALE).reshape(b, t, cells).mean(-1)
        ay = (ys + x[:, 1] * FIELD_SCALE).reshape(b, t, cells).mean(-1)
        heading = np.arctan2(x[:, 3].reshape(b, t, cells).mean(-1), x[:, 2].reshape(b, t, cells).mean(-1))
        d = np.round(heading / (np.pi / 2)).astype(int) % 4
        dist = (xs - ax[..., None, None]) ** 2 + (ys - ay[..., None, None]) ** 2
        dist = np.where(standable[:, None], dist, np.inf).reshape(b, t, cells)
        px, py = np.divmod(dist.argmin(-1), height)
        out = np.repeat(base[:, None], t, axis=1)
        out[..., 2] = np.where(doors[:, None], np.where(x[:, 4] > 0, DOOR_OPEN, DOOR_CLOSED), out[..., 2])
        bi, ti = np.meshgrid(np.arange(b), np.arange(t), indexing="ij")
        out[bi, ti, px, py] = np.stack([np.full_like(d, AGENT), np.zeros_like(d), d], axis=-1)
        return out


CODECS = {"raw": RawCodec(), "onehot": OneHotCodec(), "field": FieldCodec()}


def get_codec(name: str):
    if name not in CODECS:
        raise UcapError(f"unknown frame codec {name!r}; choose from {', '.join(CODECS)}")
    return CODECS[name]
