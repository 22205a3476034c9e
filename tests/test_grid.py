"""ucap.core.grid: the codes are minigrid's, and the IVD and the IL policy see the same agent pose."""

import numpy as np
import torch
from minigrid.core.actions import Actions
from minigrid.core.constants import COLOR_TO_IDX, OBJECT_TO_IDX, STATE_TO_IDX

from ucap.core import grid
from ucap.world.envs import make_env


def test_codes_are_minigrids():
    assert {name: getattr(grid, name.upper()) for name in OBJECT_TO_IDX} == OBJECT_TO_IDX
    assert {name: getattr(grid, f"DOOR_{name.upper()}") for name in STATE_TO_IDX} == STATE_TO_IDX
    assert (grid.MAX_OBJECT, grid.MAX_COLOR, grid.MAX_STATE) == tuple(
        max(codes.values()) for codes in (OBJECT_TO_IDX, COLOR_TO_IDX, STATE_TO_IDX))
    assert (grid.DROP, grid.TOGGLE, grid.DONE) == (Actions.drop, Actions.toggle, Actions.done)


def test_pose_map_is_the_same_from_codes_and_from_normalised_frames():
    env = make_env("goto-distractor")
    frames = [env.reset(seed=0)[0]["image"]]
    for action in (0, 2, 1, 1):
        frames.append(env.step(action)[0]["image"])
    codes = torch.as_tensor(np.stack(frames))
    pose = grid.agent_pose(codes)
    assert torch.equal(pose, grid.agent_pose_normalized(grid.normalize(codes[:, None])[:, :, 0]))
    for frame, p in zip(codes, pose):
        (x, y), = np.argwhere(frame[..., 0].numpy() == grid.AGENT)
        expected = torch.zeros_like(p)
        expected[int(frame[x, y, 2]), x, y] = 1
        assert torch.equal(p, expected)
