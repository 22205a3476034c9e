"""The route head: distances to the goal from the layout, the head on the U-Net, and its training."""

import json

import numpy as np
import pytest
import torch
from test_planner import _config, _maze_observation, datasets  # noqa: F401  (the module's data fixture)

from ucap.act.planner import Planner
from ucap.core.errors import UcapError
from ucap.core.grid import AGENT, BALL, DOOR, DOOR_CLOSED, EMPTY, WALL
from ucap.models.planner.checkpoint import load_checkpoint, saved_planner_config
from ucap.models.planner.model import PLANNER_PRESETS, PlannerConfig, build_denoiser
from ucap.models.planner.route import ROUTE_SCALE, descent_accuracy, free_distances, route_loss, route_targets
from ucap.train.planner import train_planner

torch.set_num_threads(1)


def _corridor():
    """Two rooms joined by a closed door, a wall around; a ball in the left room, the agent in the right."""
    grid = np.zeros((7, 5, 3), np.uint8)
    grid[..., 0] = EMPTY
    grid[0, :, 0] = grid[-1, :, 0] = grid[:, 0, 0] = grid[:, -1, 0] = WALL
    grid[3, :, 0] = WALL
    grid[3, 2] = (DOOR, 0, DOOR_CLOSED)
    grid[1, 1] = (BALL, 0, 0)
    grid[5, 3] = (AGENT, 0, 0)
    return grid


def test_distances_go_through_doors_and_around_walls():
    dist = free_distances(_corridor(), goal=1 * 5 + 1)  # the ball at (1, 1)
    assert dist[1, 1] == 0 and dist[2, 1] == 1 and dist[1, 2] == 1
    assert dist[3, 2] == 3  # the closed door is passable: the agent opens it
    assert dist[5, 3] == 6  # the agent's own cell counts as free
    assert (dist[0] == -1).all() and dist[3, 1] == -1  # walls are never reachable


def test_objects_block_and_unreachable_cells_are_marked():
    grid = _corridor()
    grid[3, 2] = (WALL, 0, 0)  # no door: the right room is cut off
    dist = free_distances(grid, goal=1 * 5 + 1)
    assert dist[5, 3] == -1 and dist[2, 2] == 2
    grid[2, 1] = grid[1, 2] = (BALL, 1, 0)  # two other objects box the goal in
    assert (free_distances(grid, goal=1 * 5 + 1) > 0).sum() == 0
    assert (free_distances(grid, goal=-1) == -1).all()  # no goal (off the grid): nothing to learn


def test_distances_are_searched_once_per_layout_and_goal():
    """Training asks for the same episode's layout at every step and epoch: one search, a read-only answer;
    the agent moving or an object appearing is a different question with its own answer."""
    from ucap.models.planner.route import _distances
    grid = _corridor()
    first = free_distances(grid, goal=6)
    before = _distances.cache_info()
    moved = grid.copy()
    moved[5, 3], moved[4, 3] = moved[4, 3].copy(), moved[5, 3].copy()  # the agent one cell to the left
    again = free_distances(moved, goal=6)
    assert _distances.cache_info().hits == before.hits + 1 and np.array_equal(first, again)
    assert not first.flags.writeable
    blocked = grid.copy()
    blocked[2, 1] = (BALL, 1, 0)
    assert free_distances(blocked, goal=6)[2, 1] == -1 and first[2, 1] == 1


def test_route_loss_counts_only_reachable_cells():
    grids = np.stack([_corridor(), _corridor()])
    dist = route_targets(grids, np.array([6, 6]))
    perfect = torch.where(dist >= 0, dist / ROUTE_SCALE, torch.full_like(dist, 123.0))
    assert route_loss(perfect, dist).item() == 0.0
    assert route_loss(perfect + 0.5, dist).item() > 0


def test_descent_accuracy_scores_a_map_by_the_way_it_points():
    dist = route_targets(_corridor()[None], np.array([6]))
    assert descent_accuracy(dist, dist) == 1.0
    assert descent_accuracy(-dist, dist) < 0.3  # uphill: right only where a cell has no other way


@pytest.mark.parametrize("grid", [(8, 8), (19, 19)])
def test_the_head_predicts_a_map_and_leaves_the_plan_unchanged(grid):  # the "head" design
    config = PlannerConfig(grid=grid, unet=PLANNER_PRESETS["tiny"].unet, text_dim=16, codec="field",
                           layout="stacked", goal_head=True)
    plain, routed = build_denoiser(config), build_denoiser(PlannerConfig(**{**config.__dict__, "route": "head"}))
    missing = routed.load_state_dict(plain.state_dict(), strict=False).missing_keys
    assert sorted(missing) == ["net.route.bias", "net.route.weight"]
    from ucap.models.planner.codec import get_codec
    codec = get_codec("field")
    x = torch.randn(2, codec.channels, 3, *grid)
    kwargs = dict(x0=torch.randn(2, codec.context_channels, *grid), text=torch.randn(2, 16),
                  agent=torch.ones(2, 19))
    sigma = torch.full((2,), 1.0)
    assert torch.equal(plain(x, sigma, **kwargs), routed(x, sigma, **kwargs))
    assert routed.net.route_pred.shape == (2, *grid)


def test_route_needs_the_stacked_layout_and_the_grounding_stage():
    with pytest.raises(UcapError, match="stacked"):
        PlannerConfig(grid=(8, 8), layout="time", goal_head=True, route="input")
    with pytest.raises(UcapError, match="grounding"):
        PlannerConfig(grid=(8, 8), layout="stacked", route="input")
    with pytest.raises(UcapError, match="unknown route"):
        PlannerConfig(grid=(8, 8), layout="stacked", goal_head=True, route="magic")


@pytest.mark.parametrize("route", ["head", "input"])
def test_warm_start_adds_a_route_stage_that_trains(datasets, tmp_path, route):  # noqa: F811
    small = train_planner(_config(datasets, tmp_path / "8x8", steps=2), progress=False)
    assert saved_planner_config(load_checkpoint(small / "best.pt")).route == "none"  # off by default
    # A vanishing learning rate: every weight the source has is carried over; the route stage is new.
    maze = train_planner(_config(datasets, tmp_path / "maze", data=str(datasets["maze"]), val_data=None, steps=2,
                                 batch_size=8, lr=1e-12, warm_start=str(small), route=route), progress=False)
    source, state = load_checkpoint(small / "best.pt"), load_checkpoint(maze / "last.pt")
    assert saved_planner_config(state).route == route and json.loads(state["train_config"])["route"] == route
    for key, value in source["ema"].items():
        grown = state["model"][key]
        assert torch.allclose(grown[:, :value.shape[1]] if grown.shape != value.shape else grown, value,
                              atol=1e-6), key
    assert any(key.startswith("net.route.") for key in state["model"])
    logged = [json.loads(line) for line in (maze / "log.jsonl").read_text().splitlines()]
    assert any(0 <= entry.get("val_route_accuracy", -1) <= 1 for entry in logged)
    assert Planner.load(maze).plan(*_maze_observation(), sampler="euler", nfe=2).shape == (1, 3, 19, 19, 3)
    with pytest.raises(UcapError, match="route none"):  # resuming a run without one cannot add one
        train_planner(_config(datasets, tmp_path / "8x8", steps=4, route=route), resume=True, progress=False)


def test_the_route_stage_starts_as_the_source_planner(datasets, tmp_path):  # noqa: F811
    """The new input plane has a zero weight: until it trains, the plans are the warm start's."""
    config = PlannerConfig(grid=(19, 19), unet=PLANNER_PRESETS["tiny"].unet, text_dim=16, codec="field",
                           layout="stacked", goal_head=True)
    plain, routed = build_denoiser(config), build_denoiser(PlannerConfig(**{**config.__dict__, "route": "input"}))
    from ucap.train.planner import with_route_plane
    routed.load_state_dict(with_route_plane(plain.state_dict(), routed), strict=False)
    from ucap.models.planner.codec import get_codec
    codec = get_codec("field")
    x = torch.randn(2, codec.channels, 3, 19, 19)
    kwargs = dict(x0=torch.randn(2, codec.context_channels, 19, 19), text=torch.randn(2, 16), agent=torch.ones(2, 19))
    torch.nn.init.normal_(routed.net.route.unet.out.weight)  # a route map that is not all zeros
    sigma = torch.full((2,), 1.0)
    assert torch.allclose(plain(x, sigma, **kwargs), routed(x, sigma, **kwargs), atol=1e-5)
    assert routed.net.route_pred.abs().sum() > 0


def test_the_route_stage_is_plain_convolutions_and_older_planners_keep_their_attention():
    """Today's route stage has no attention (benchmarks/route_stage.py); a planner saved before that, whose config
    has no ``route_attention``, is rebuilt with its attention blocks so that its weights load."""
    from ucap.models.planner.unet import AttentionBlock

    config = PlannerConfig(grid=(19, 19), unet=PLANNER_PRESETS["tiny"].unet, text_dim=16, codec="field",
                           layout="stacked", goal_head=True, route="input")
    attends = lambda net: any(isinstance(m, AttentionBlock) for m in net.route.modules())  # noqa: E731
    assert not config.route_attention and not attends(build_denoiser(config).net)
    saved = config.to_dict()
    del saved["route_attention"]
    old = PlannerConfig.from_dict(saved)
    assert old.route_attention and attends(build_denoiser(old).net)
    weights = build_denoiser(old).state_dict()
    build_denoiser(PlannerConfig.from_dict(saved)).load_state_dict(weights)  # strict: every key fits
    with pytest.raises(RuntimeError, match="Unexpected key"):
        build_denoiser(config).load_state_dict(weights)
