"""minigrid's own BabyAI levels, run as a user runs them: ``gymnasium.make("BabyAI-...")`` and
``FullyObsWrapper``, the shipped agents acting on what the env returns.

A level with more distractors than the agents were trained on (GoToLocal has 8 objects, the shipped set saw 4)
is the model's business, not an error: these tests fail if such a level is refused again. A grid of another
size is refused, with one line.
"""

from __future__ import annotations

import gymnasium
import minigrid  # noqa: F401  (registers the BabyAI levels)
import numpy as np
import pytest
from minigrid.wrappers import FullyObsWrapper

import ucap
from ucap.core.embodiments import get_embodiment
from ucap.core.errors import UcapError
from ucap.core.grid import DONE

SHIPPED = "pretrained:goto-distractor"
STANDARD = get_embodiment("standard").action_set


def _loop(level: str, agent, episodes: int, steps: int = 40, raw: bool = False) -> tuple[int, set[int]]:
    """Successes over ``episodes`` seeds of a plain upstream loop, and the actions the agent took. An episode
    not solved in ``steps`` actions counts as lost (an 8x8 GoTo takes the expert at most about 15; upstream's
    own limit, 64, would only make a lost episode slower to lose). ``raw``: minigrid's own 7x7 view, no
    wrapper."""
    env = gymnasium.make(level) if raw else FullyObsWrapper(gymnasium.make(level))
    wins, actions = 0, set()
    for seed in range(episodes):
        obs, _ = env.reset(seed=seed)
        agent.reset()
        for _ in range(steps):
            action = agent.act(obs)
            actions.add(action)
            obs, reward, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                wins += reward > 0
                break
    return wins, actions


@pytest.fixture(scope="module")
def shipped():  # one thread on batches too: the test workers share the machine's cores
    return {"ucap": ucap.load_agent(SHIPPED, embodiment="standard", threads=1),
            "il": ucap.load_agent(policy=SHIPPED, embodiment="standard", threads=1)}


@pytest.mark.parametrize("level", ["BabyAI-GoToLocalS8N7-v0", "BabyAI-GoToLocal-v0", "BabyAI-GoToRedBall-v0"])
@pytest.mark.parametrize("method", ["ucap", "il"])
def test_an_upstream_level_with_more_distractors_is_taken_and_solved(level, method, shipped):
    wins, actions = _loop(level, shipped[method], episodes=4)
    assert actions <= STANDARD  # minigrid's own action ids: the standard agent's primitives are its actions
    assert wins >= {"ucap": 3, "il": 2}[method], f"{method} solved {wins} of 4 episodes of {level}"


def test_the_levels_own_count_of_distractors_upstream(shipped):
    """S8N3 is goto-distractor's layout family (3 distractors), built by minigrid itself."""
    wins, _ = _loop("BabyAI-GoToLocalS8N3-v0", shipped["ucap"], episodes=4)
    assert wins == 4


def test_an_upstream_grid_of_another_size_is_refused_in_one_line(shipped):
    env = FullyObsWrapper(gymnasium.make("BabyAI-GoToObjMaze-v0"))
    obs, _ = env.reset(seed=0)
    with pytest.raises(UcapError, match=r"^obs\['image'\] is 22x22, but goto-distractor is 8x8$"):
        shipped["ucap"].act(obs)


def _vector_loop(agent, num_envs: int, calls: int):
    """A user's vector-env loop (gymnasium's default autoreset, NEXT_STEP): the batches of actions, the done
    masks the agent was given, and the episodes won and ended."""
    envs = gymnasium.make_vec("BabyAI-GoToLocalS8N3-v0", num_envs=num_envs, vectorization_mode="sync",
                              wrappers=[FullyObsWrapper])
    obs, _ = envs.reset(seed=0)
    agent.reset()
    done = np.zeros(num_envs, dtype=bool)
    batches, masks, wins, ended = [], [], 0, 0
    for _ in range(calls):
        actions = agent.act(obs, done=done)
        batches.append(actions), masks.append(done)
        obs, reward, terminated, truncated, _ = envs.step(actions)
        done = terminated | truncated
        wins, ended = wins + int((reward > 0).sum()), ended + int(done.sum())
    envs.close()
    return np.array(batches), np.array(masks), wins, ended


@pytest.mark.parametrize("method", ["ucap", "il"])
def test_a_vector_env_is_driven_by_one_batched_act(method, shipped):
    batches, masks, wins, ended = _vector_loop(shipped[method], num_envs=4, calls=30)
    assert batches.shape == (30, 4) and set(np.unique(batches)) <= STANDARD
    assert (batches[masks] == DONE).all()  # an env restarting ignores its action: it gets the no-op
    assert ended >= 6 and wins >= ended - 1, f"{method} won {wins} of {ended} episodes"


def test_the_batched_policy_acts_as_it_does_on_each_env_alone(shipped):
    """The IL policy is deterministic: batched over a vector env, each env gets the action its own loop gets."""
    envs = gymnasium.make_vec("BabyAI-GoToLocalS8N7-v0", num_envs=3, vectorization_mode="sync",
                              wrappers=[FullyObsWrapper])
    obs, _ = envs.reset(seed=5)
    policy = shipped["il"]
    batched = policy.act(obs, done=np.zeros(3, dtype=bool))
    alone = [policy.act({key: obs[key][i] for key in ("image", "direction", "mission")}) for i in range(3)]
    assert list(batched) == alone


def test_a_batch_without_a_mission_per_env_is_refused_in_one_line(shipped):
    batch = {"image": np.zeros((2, 8, 8, 3), np.uint8), "direction": np.zeros(2, int), "mission": ("go to a key",)}
    with pytest.raises(UcapError, match=r"^a batch of observations has image, direction and mission for each of "
                                        r"its 2 envs$"):
        shipped["ucap"].act(batch)


def test_the_maze_set_takes_minigrids_own_19x19_maze():
    """``pretrained:goto-distractor-large`` on minigrid's own 3x3-room maze (``GoToObjMazeS7``: one object, doors
    to open), through ``FullyObsWrapper``: its grid is the maze set's, so it is taken and solved."""
    agent = ucap.load_agent("pretrained:goto-distractor-large", embodiment="standard", threads=1)
    wins, actions = _loop("BabyAI-GoToObjMazeS7-v0", agent, episodes=3, steps=120)
    assert actions <= STANDARD and wins >= 2, f"solved {wins} of 3"


@pytest.mark.parametrize("level", ["BabyAI-GoToLocal-v0", "BabyAI-GoToLocalS8N3-v0"])
@pytest.mark.parametrize("method", ["ucap", "il"])
def test_minigrids_raw_partial_view_is_taken_through_a_map_of_what_the_agent_saw(level, method, shipped):
    wins, actions = _loop(level, shipped[method], episodes=4, raw=True)
    assert actions <= STANDARD and wins >= 3, f"{method} solved {wins} of 4 raw-view episodes of {level}"


def test_the_map_of_the_views_is_the_room_the_agent_walked_in():
    """Dead reckoning over the learned dynamics and the seen walls place every seen cell where it is: at every
    step, each cell of the map the agent has seen is the env's own cell, and the agent is where it stands."""
    from ucap.act.viewmap import ViewMap
    from ucap.models.dynamics import LearnedDynamics

    env = gymnasium.make("BabyAI-GoToLocal-v0")
    rng = np.random.default_rng(0)
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        view_map = ViewMap((8, 8), get_embodiment("standard"), LearnedDynamics.load(SHIPPED))
        for _ in range(25):
            frame = view_map.observe(obs)
            truth = FullyObsWrapper(env).observation(obs)["image"]
            assert frame is not None  # an 8x8 room is placed from the first view
            for (x, y) in view_map.cells:
                cell = (x + view_map.offset[0], y + view_map.offset[1])
                assert (frame[cell] == truth[cell]).all() or frame[cell][0] == 10, (seed, cell)  # 10: the agent
            assert tuple(np.argwhere(frame[..., 0] == 10)[0]) == tuple(env.unwrapped.agent_pos)
            action = int(rng.choice([0, 1, 2, 2, 2]))  # left, right, forward (into walls and objects too)
            view_map.acted(action, obs["direction"])
            obs, *_ = env.step(action)


def test_a_raw_view_of_a_level_the_model_cannot_place_is_refused_in_one_line(shipped):
    env = gymnasium.make("BabyAI-GoToObjMazeS7-v0")
    obs, _ = env.reset(seed=0)
    with pytest.raises(UcapError, match="do not fit the 8x8 room walled around"):
        shipped["ucap"].act(obs)


def test_a_full_grid_of_7x7_is_a_grid_of_another_size_not_a_view(shipped):
    env = FullyObsWrapper(gymnasium.make("BabyAI-GoToLocalS7N4-v0"))
    obs, _ = env.reset(seed=0)
    with pytest.raises(UcapError, match=r"^obs\['image'\] is 7x7, but goto-distractor is 8x8$"):
        shipped["ucap"].act(obs)
