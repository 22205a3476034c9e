"""The planning window: plans drawn around the agent and pasted back into the whole grid."""

import numpy as np
import pytest
import torch
from test_planner import _config, datasets  # noqa: F401  (the module's data fixture)

from ucap.act.planner import Planner
from ucap.core.errors import UcapError
from ucap.core.grid import AGENT, WALL
from ucap.models.planner.checkpoint import load_checkpoint, saved_planner_config
from ucap.models.planner.model import PLANNER_PRESETS, PlannerConfig
from ucap.models.planner.window import crop, crop_maps, origins, paste
from ucap.train.planner import train_planner
from ucap.world.envs import make_env
from ucap.world.frames import agent_cells, static_layout_kept

torch.set_num_threads(1)


def _maze(seed):
    obs, _ = make_env("goto-distractor-large", "standard").reset(seed=seed)
    return obs["image"]


def test_the_window_is_centred_on_the_agent_and_walled_beyond_the_grid():
    grid = _maze(0)
    (ax, ay), = agent_cells(grid)
    corner = grid.copy()  # the agent moved to the top-left inner cell: most of its window is outside
    corner[ax, ay] = grid[1, 1]
    corner[1, 1] = grid[ax, ay]
    frames = np.stack([grid, corner])
    origin = origins(frames, 9)
    assert origin.tolist() == [[ax - 4, ay - 4], [-3, -3]]
    windows = crop(frames, origin, 9)
    assert windows.shape == (2, 9, 9, 3)
    assert (windows[:, 4, 4, 0] == AGENT).all()
    assert (windows[1, :4, :, 0] == WALL).all() and (windows[1, :, :4, 0] == WALL).all()
    assert np.array_equal(windows[1, 3:, 3:], corner[:6, :6])


def test_pasting_the_windows_back_changes_nothing_outside_them():
    frames = np.stack([_maze(1), _maze(2)])
    origin = origins(frames, 9)
    same = paste(crop(frames[:, None], origin, 9), frames, origin)
    assert np.array_equal(same[:, 0], frames)
    planned = crop(frames[:, None], origin, 9).repeat(2, axis=1)
    planned[:, 1, 4, 4], planned[:, 1, 4, 3] = planned[:, 0, 4, 3], planned[:, 0, 4, 4]  # the agent swaps cells
    pasted = paste(planned, frames, origin)
    changed = np.argwhere((pasted[:, 1] != frames).any(-1))
    for i, x, y in changed:
        assert 0 <= x - origin[i, 0] < 9 and 0 <= y - origin[i, 1] < 9
    assert len(changed) == 4  # two cells in each of the two grids


def test_cropped_maps_are_the_maps_under_the_window_and_the_fill_outside():
    maps = torch.arange(2 * 2 * 6 * 5, dtype=torch.float32).reshape(2, 2, 6, 5)
    origin = torch.tensor([[-2, 1], [3, -1]])
    outside = torch.tensor([[-1.0, -2.0], [-3.0, -4.0]])
    windows = crop_maps(maps, origin, 4, outside)
    for i in range(2):
        for c in range(2):
            for u in range(4):
                for v in range(4):
                    x, y = int(origin[i, 0]) + u, int(origin[i, 1]) + v
                    inside = 0 <= x < 6 and 0 <= y < 5
                    assert windows[i, c, u, v] == (maps[i, c, x, y] if inside else outside[i, c])


def test_a_window_needs_a_codec_that_copies_the_layout_and_no_example_frames():
    base = dict(grid=(19, 19), unet=PLANNER_PRESETS["tiny"].unet, text_dim=16, layout="stacked", window=9)
    PlannerConfig(codec="field", **base)
    with pytest.raises(UcapError, match="window"):
        PlannerConfig(codec="raw", **base)
    with pytest.raises(UcapError, match="window"):
        PlannerConfig(codec="field", conditioning="example", **base)
    with pytest.raises(UcapError, match="window"):
        PlannerConfig(codec="field", **{**base, "window": 2})


def test_a_windowed_maze_planner_warm_started_from_8x8_plans_whole_valid_grids(datasets, tmp_path):  # noqa: F811
    small = train_planner(_config(datasets, tmp_path / "8x8", steps=2), progress=False)
    maze = train_planner(_config(datasets, tmp_path / "maze", data=str(datasets["maze"]), val_data=None, steps=4,
                                 batch_size=8, warm_start=str(small), route="input", window=9), progress=False)
    config = saved_planner_config(load_checkpoint(maze / "best.pt"))
    assert config.window == 9 and config.grid == (19, 19) and config.route == "input"
    frames = np.stack([_maze(3), _maze(4)])
    planner = Planner.load(maze)
    plans = planner.plan(frames, ["go to the red ball"] * 2, ["standard", "standard"], sampler="euler", nfe=2)
    assert plans.shape == (2, 3, 19, 19, 3)
    assert planner.denoiser.net.route_pred.shape == (2, 19, 19)  # the route stage read the whole grid
    origin = origins(frames, 9)
    for i in range(2):
        for frame in plans[i]:
            assert len(agent_cells(frame)) == 1 and static_layout_kept(frame, frames[i])
            changed = np.argwhere((frame != frames[i]).any(-1))
            assert ((changed >= origin[i]) & (changed < origin[i] + 9)).all()
    resumed = train_planner(_config(datasets, tmp_path / "maze", data=str(datasets["maze"]), val_data=None, steps=6,
                                    batch_size=8, warm_start=str(small), route="input", window=9), resume=True,
                            progress=False)
    assert saved_planner_config(load_checkpoint(resumed / "last.pt")).window == 9  # a resumed run keeps it
