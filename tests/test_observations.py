"""Observation spaces (issue 54): an agent is its actions plus what it sees. The registry, the command line,
the envs (egocentric = minigrid's own gen_obs, pixels = its agent-view rendering) and the datasets of
partial-view agents (their own views only, no full grid beside them); full-view agents stay as they were."""

import json

import gymnasium
import numpy as np
import pytest
from conftest import run_main
from minigrid.minigrid_env import MiniGridEnv

from ucap.core.embodiments import get_embodiment, load_embodiments, parse_agents, register_embodiment
from ucap.core.errors import UcapError
from ucap.core.observations import OBSERVATIONS
from ucap.data.generate import GenerationConfig, generate
from ucap.data.store import open_dataset, write_mix
from ucap.world.envs import make_env
from ucap.world.expert import expert_plan

EGO = "ego_std=left,right,forward,pickup,drop,toggle,done@egocentric"
PIX = "pix_std=left,right,forward,pickup,drop,toggle,done@pixels"


def test_the_observation_is_part_of_the_embodiment(fresh_registry):
    eye = register_embodiment("eye", ["left", "right", "forward", "done"], observation="egocentric")
    assert eye.observation == "egocentric" and eye.to_dict()["observation"] == "egocentric"
    assert get_embodiment("eye=left,right,forward,done@egocentric") is eye  # the same definition again
    assert get_embodiment(eye.definition()) is eye
    with pytest.raises(UcapError, match="already defined as left,right,forward,done@egocentric"):
        get_embodiment("eye=left,right,forward,done")  # a name means one action set and one view
    # full stays the default, and a full-view agent's record (datasets, checkpoints, stage keys) has no new key
    assert get_embodiment("standard").observation == "full"
    assert "observation" not in get_embodiment("standard").to_dict()
    assert "observation" not in register_embodiment("crab", ["forward", "right"]).to_dict()


def test_command_line_definitions_parse_and_bad_observations_are_one_line(fresh_registry):
    agents = parse_agents("a=left,right,forward@egocentric,standard,b=forward,right@pixels,c=forward,done")
    assert [(e.name, e.actions, e.observation) for e in agents] == [
        ("a", (0, 1, 2), "egocentric"), ("standard", (0, 1, 2, 3, 4, 5, 6), "full"), ("b", (2, 1), "pixels"),
        ("c", (2, 6), "full")]
    result = run_main(["expert", "--level", "goto", "--agent", "x=left,right,forward,done@xray", "--episodes", "1"])
    assert result.returncode != 0 and result.stderr.count("\n") == 1
    assert "unknown observation 'xray' of agent 'x'; choose full, egocentric, pixels" in result.stderr
    listing = run_main(["agents"]).stdout
    assert all(name in listing for name in OBSERVATIONS)


def test_embodiments_files_give_observations(fresh_registry, tmp_path):
    (tmp_path / "a.toml").write_text('crab = ["forward"]\n[eye]\nactions = ["left", "forward"]\n'
                                     'observation = "pixels"\n')
    crab, eye = load_embodiments(tmp_path / "a.toml")
    assert (crab.observation, eye.observation, eye.actions) == ("full", "pixels", (0, 2))
    (tmp_path / "b.json").write_text(json.dumps({"ego2": {"actions": ["right"], "observation": "egocentric"}}))
    assert load_embodiments(tmp_path / "b.json")[0].observation == "egocentric"


def test_egocentric_observations_are_minigrids_own_view():
    env = make_env("goto-distractor", EGO)
    obs, _ = env.reset(seed=5)
    assert env.observation_space["image"].shape == (7, 7, 3) and env.observation_space.contains(obs)
    plan = expert_plan(env)  # the expert reads the simulator, not the view
    assert plan
    for action in plan:
        assert np.array_equal(obs["image"], MiniGridEnv.gen_obs(env)["image"])
        assert obs["direction"] == env.agent_dir
        obs, _, terminated, _, info = env.step(action)
    assert terminated and info["success"]
    assert np.array_equal(obs["image"], MiniGridEnv.gen_obs(env)["image"])


def test_pixels_are_minigrids_agent_view_rendering():
    env = gymnasium.make("ucap/GoToDistractor-v0", agent=PIX)
    obs, _ = env.reset(seed=2)
    assert obs["image"].shape == (56, 56, 3) and env.observation_space.contains(obs)
    assert np.array_equal(obs["image"], env.unwrapped.get_frame(tile_size=8, agent_pov=True))
    obs, *_ = env.step(1)
    assert np.array_equal(obs["image"], env.unwrapped.get_frame(tile_size=8, agent_pov=True))


def test_full_view_envs_are_unchanged():
    env = make_env("goto-distractor", "standard")
    obs, _ = env.reset(seed=5)
    assert obs["image"].shape == (8, 8, 3) and np.array_equal(obs["image"], env.full_grid())


def test_an_egocentric_dataset_holds_the_agents_own_views_only(tmp_path):
    path = generate(GenerationConfig("goto-distractor", EGO, 6, block_size=3), tmp_path / "ego.zarr", workers=1)
    ds = open_dataset(path)
    assert ds.observation == "egocentric" and ds.attrs["frame_shape"] == [7, 7, 3] and ds.grid == (8, 8)
    assert ds.attrs["embodiments"] and get_embodiment(int(ds.agents[0])).observation == "egocentric"
    shapes = {name: arr.shape for name, arr in ds.sources[0].group.arrays()}
    assert shapes["frames"][1:] == (7, 7, 3)
    assert not any(len(s) > 1 and s[1:3] == (8, 8) for s in shapes.values())  # no full grid anywhere
    env = make_env("goto-distractor", EGO)
    for i in range(len(ds)):  # each stored view is gen_obs() of the same state, replayed
        episode = ds.episode(i)
        obs, _ = env.reset(seed=episode["seed"])
        views = [obs["image"]]
        for action in episode["actions"]:
            views.append(env.step(int(action))[0]["image"])
        assert np.array_equal(np.stack(views), episode["frames"])
    summary = run_main(["info", path]).stdout
    assert "egocentric" in summary


def test_pools_hold_one_observation_space(tmp_path):
    ego = generate(GenerationConfig("goto", EGO, 2, block_size=2), tmp_path / "ego.zarr", workers=1)
    ego2 = generate(GenerationConfig("goto", "ego_nl=right,forward,pickup,drop,toggle,done@egocentric", 2,
                                     block_size=2), tmp_path / "ego2.zarr", workers=1)
    full = generate(GenerationConfig("goto", "standard", 2, block_size=2), tmp_path / "std.zarr", workers=1)
    pooled = open_dataset(write_mix([ego, ego2], tmp_path / "pool.zarr"))  # two egocentric agents: one pool
    assert pooled.observation == "egocentric" and len(set(pooled.agents.tolist())) == 2
    with pytest.raises(UcapError, match=r"holds one observation space, these datasets see differently: "
                                        r"egocentric \(.*ego.zarr\), full \(.*std.zarr\)"):
        write_mix([ego, full], tmp_path / "bad.zarr")


def test_pixel_datasets_store_renderings(tmp_path):
    path = generate(GenerationConfig("goto", PIX, 2, block_size=2), tmp_path / "pix.zarr", workers=1)
    ds = open_dataset(path)
    assert ds.observation == "pixels" and ds.episode(0)["frames"].shape[1:] == (56, 56, 3)


def test_full_view_datasets_keep_their_fingerprint():
    # the values of main before observation spaces: the same blocks, reused
    assert GenerationConfig("goto-distractor", "standard", 20, block_size=10).block_fingerprint() == "99d41543b59b9395"
