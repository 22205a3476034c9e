"""Levels: gymnasium API, layouts, observations, determinism, BabyAI success."""

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from minigrid.wrappers import FullyObsWrapper

import ucap  # noqa: F401  (registers the ucap/ ids)
from ucap.core.embodiments import PAPER_AGENTS
from ucap.core.errors import UcapError
from ucap.world.envs import INSTRUCTIONS, LEVELS, get_level, make_env
from ucap.world.expert import expert_plan

LEVEL_NAMES = list(LEVELS)
#: The paper's agents, the union and an agent defined where it is used (registered by the env).
AGENTS = [*PAPER_AGENTS, 8, "test_levels_crab=left_move_no_turn,right_move_no_turn,forward,done"]


@pytest.mark.parametrize("level", LEVEL_NAMES)
@pytest.mark.parametrize("agent", AGENTS)
def test_check_env(level, agent):
    env = gymnasium.make(LEVELS[level].gym_id, agent=agent)
    check_env(env.unwrapped, skip_render_check=True)
    env.close()


@pytest.mark.parametrize("agent", AGENTS)
def test_info_carries_the_legal_action_mask(agent):
    from ucap.core.embodiments import NUM_PRIMITIVES, get_embodiment

    env = gymnasium.make("ucap/GoToDistractor-v0", agent=agent)
    _, info = env.reset(seed=0)
    legal = set(get_embodiment(agent).actions)
    expected = np.array([int(a in legal) for a in range(NUM_PRIMITIVES)], dtype=np.int8)
    assert info["action_mask"].dtype == np.int8 and np.array_equal(info["action_mask"], expected)
    for action in (0, 9, 13):  # legal or not, every step reports the same mask
        *_, info = env.step(action)
        assert np.array_equal(info["action_mask"], expected) and info["legal"] == (action in legal)
    info["action_mask"][:] = 0  # a copy: changing it changes nothing in the env
    assert np.array_equal(env.step(6)[-1]["action_mask"], expected)


@pytest.mark.parametrize("level,size,max_steps", [("goto", 8, 64), ("goto-distractor", 8, 64),
                                                  ("goto-distractor-large", 19, 441)])
def test_level_geometry(level, size, max_steps):
    env = make_env(level)
    obs, _ = env.reset(seed=0)
    assert obs["image"].shape == (size, size, 3) and obs["image"].dtype == np.uint8
    assert env.max_steps == max_steps


def count_objects(image):
    return int(np.isin(image[..., 0], (5, 6, 7)).sum())


def test_object_counts_and_doors():
    for seed in range(20):
        assert count_objects(make_env("goto").reset(seed=seed)[0]["image"]) == 1
        assert count_objects(make_env("goto-distractor").reset(seed=seed)[0]["image"]) == 4
        maze = make_env("goto-distractor-large").reset(seed=seed)[0]["image"]
        assert count_objects(maze) == 7
        doors = maze[..., 0] == 4
        assert doors.sum() >= 8 and (maze[..., 2][doors] == 1).all()  # all closed, none locked


def test_instructions_are_the_18_fixed_ones():
    env = make_env("goto")
    seen = set()
    for seed in range(400):
        obs, _ = env.reset(seed=seed)
        color, kind = obs["mission"].removeprefix("go to the ").split()
        seen.add((color, kind))
    assert seen == set(INSTRUCTIONS)
    fixed = make_env("goto-distractor", instruction=("red", "ball"))
    for seed in range(10):
        assert fixed.reset(seed=seed)[0]["mission"] in ("go to the red ball", "go to a red ball")


def test_observation_matches_fully_obs_wrapper():
    env = make_env("goto-distractor-large", "standard")
    wrapped = FullyObsWrapper(make_env("goto-distractor-large", "standard"))
    obs, _ = env.reset(seed=5)
    wobs, _ = wrapped.reset(seed=5)
    rng = np.random.default_rng(0)
    for _ in range(200):
        assert np.array_equal(obs["image"], wrapped.observation(wobs)["image"])
        assert obs["direction"] == wobs["direction"] and obs["mission"] == wobs["mission"]
        a = int(rng.choice([0, 1, 2, 5]))
        obs, *_ = env.step(a)
        wobs, *_ = wrapped.step(a)


@pytest.mark.parametrize("level", LEVEL_NAMES)
def test_same_seed_same_layout_and_trajectory(level):
    def rollout(agent):
        env = make_env(level, agent)
        obs, _ = env.reset(seed=123)
        frames = [obs["image"]]
        rng = np.random.default_rng(1)
        for a in rng.choice(env.embodiment.actions, size=30):
            obs, reward, terminated, truncated, _ = env.step(a)
            frames.append(obs["image"])
            if terminated:
                break
        return np.stack(frames), obs["mission"]

    a, b = rollout("dir8"), rollout("dir8")
    assert np.array_equal(a[0], b[0]) and a[1] == b[1]
    # The layout depends on the seed only, not on the agent.
    first_std = make_env(level, "standard").reset(seed=123)[0]["image"]
    first_wsad = make_env(level, "wsad").reset(seed=123)[0]["image"]
    assert np.array_equal(first_std, first_wsad)
    # And different seeds give different layouts.
    other = make_env(level, "standard").reset(seed=124)[0]["image"]
    assert not np.array_equal(first_std, other)


def test_success_and_reward_are_babyai_goto():
    env = make_env("goto-distractor", "standard")
    env.reset(seed=11)
    plan = expert_plan(env)
    for i, a in enumerate(plan):
        obs, reward, terminated, truncated, info = env.step(a)
        if i < len(plan) - 1:
            assert not terminated and reward == 0.0
    assert terminated and info["success"]
    assert reward == pytest.approx(1 - 0.9 * len(plan) / 64)
    front = obs["image"][tuple(env.front_pos)]
    color, kind = obs["mission"].split()[-2:]
    assert (front[0], front[1]) == ({"key": 5, "ball": 6, "box": 7}[kind],
                                    ["red", "green", "blue", "purple", "yellow", "grey"].index(color))


def test_success_is_checked_after_any_action():
    # An illegal action while already facing the target still succeeds (BabyAI checks every step).
    env = make_env("goto-distractor", "no_left")
    env.reset(seed=11)
    plan = expert_plan(env)
    for a in plan[:-1]:
        env.step(a)
    *_, terminated, _, info = env.step(plan[-1])
    assert info["success"]


def test_sampling_rejected_is_silenced(capfd):
    env = make_env("goto-distractor-large")
    for seed in range(30):
        env.reset(seed=seed)
    assert "Sampling rejected" not in capfd.readouterr().out


def test_registered_ids_accept_agent_by_name_or_id():
    by_name = gymnasium.make("ucap/GoToDistractor-v0", agent="dir8")
    by_id = gymnasium.make("ucap/GoToDistractor-v0", agent=5)
    assert by_name.unwrapped.embodiment is by_id.unwrapped.embodiment
    assert get_level("ucap/GoTo-v0").name == "goto"


def test_bad_level_and_agent():
    with pytest.raises(UcapError, match="unknown level"):
        make_env("goto-huge")
    with pytest.raises(UcapError, match="unknown agent"):
        make_env("goto", "moonwalker")
    with pytest.raises(UcapError, match="unknown instruction"):
        make_env("goto", instruction=("pink", "ball"))
