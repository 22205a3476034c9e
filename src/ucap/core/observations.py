"""Observation spaces: what an agent sees, the second half of its embodiment.

An agent is its action set plus its observation space (:class:`ucap.core.embodiments.Embodiment`
``observation``), one of:

* ``full`` (the default, every agent before this module): the whole grid as minigrid's codes,
  ``(W, H, 3)`` indexed ``[x, y]``, the agent written into its cell (``FullyObsWrapper``'s grid);
* ``egocentric``: minigrid's own partial view, exactly ``MiniGridEnv.gen_obs()['image']``: the
  ``7 x 7 x 3`` codes of the cells in front of the agent (the agent at view cell ``(3, 6)`` facing
  up, walls hiding what lies behind them, unseen cells ``(0, 0, 0)``), no agent cell;
* ``pixels``: the same partial view rendered as RGB, ``56 x 56 x 3`` uint8 (8 pixels per cell, what
  minigrid's ``RGBImgPartialObsWrapper`` gives by default: ``env.get_frame(tile_size=8,
  agent_pov=True)``), an image indexed ``[row, column]``.

Every observation keeps minigrid's ``direction`` (a compass) and ``mission``. Partial views are
why models of those agents see a history (:data:`HISTORY` frames for the IL policies) and their
directions. The renderers live with the envs (:mod:`ucap.world.envs.embodied`); this module is the
names, shapes and the networks' view of each, so that core, data and models agree without the envs.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from ucap.core.errors import UcapError

if TYPE_CHECKING:
    import torch

#: The observation spaces and what each one is (``ucap agents``, ``--help``).
OBSERVATIONS = {
    "full": "the whole grid, minigrid codes (W x H x 3)",
    "egocentric": "minigrid's 7x7 partial view, codes (env.gen_obs()['image'], 7 x 7 x 3)",
    "pixels": "the 7x7 partial view rendered as RGB at 8 pixels per cell (56 x 56 x 3)",
}
FULL = "full"
#: minigrid's default view size (``agent_view_size``) and the pixels per cell of ``pixels``.
VIEW = 7
TILE = 8
#: Frames an IL policy of a partial-view agent sees: the current view and the 3 before it (zeros before the
#: episode's first frame), so that what left the view a few steps ago is still an input.
HISTORY = 4


def check_observation_name(observation, agent: str = "") -> str:
    """``observation`` if it names an observation space, else one clear :class:`UcapError`."""
    if observation not in OBSERVATIONS:
        whose = f" of agent {agent!r}" if agent else ""
        raise UcapError(f"unknown observation {observation!r}{whose}; choose {', '.join(OBSERVATIONS)} "
                        "(define an agent as NAME=PRIMITIVE,...@OBSERVATION)")
    return observation


def is_partial(observation: str) -> bool:
    """Whether the agent sees part of the grid only (egocentric or pixels)."""
    return observation != FULL


def frame_shape(observation: str, grid: tuple[int, int]) -> tuple[int, int, int]:
    """The shape of one observation ``image`` of a level whose grid is ``grid`` (width, height)."""
    if observation == FULL:
        return (int(grid[0]), int(grid[1]), 3)
    if observation == "egocentric":
        return (VIEW, VIEW, 3)
    return (VIEW * TILE, VIEW * TILE, 3)


def network_frames(frames, observation: str) -> torch.Tensor:
    """uint8 frames ``(..., T, X, Y, 3)`` -> float ``(..., 3, T, X, Y)`` in about [-1, 1]: codes as
    :func:`ucap.core.grid.normalize`, pixels scaled from 0..255."""
    import torch

    from ucap.core.grid import normalize

    if observation != "pixels":
        return normalize(frames)
    return (torch.as_tensor(frames).float() / 127.5 - 1.0).movedim(-1, -4)


def direction_planes(directions, shape: tuple[int, int]) -> torch.Tensor:
    """One-hot directions ``(B,)`` as constant maps ``(B, 4, X, Y)``: the compass of a partial view, which
    has no agent cell to read the pose from (:func:`ucap.core.grid.agent_pose` of a full grid)."""
    import torch
    import torch.nn.functional as F

    one_hot = F.one_hot(torch.as_tensor(directions).long().clamp(0, 3), 4).float()
    return one_hot[:, :, None, None].expand(-1, -1, *shape)
