"""The expert is optimal, deterministic and always succeeds.

Optimality is checked against an independent method: a plain breadth-first
search that drives the real environment (saving and restoring its state),
so it shares no code with the expert's transition tables.
"""

from collections import deque

import numpy as np
import pytest

from ucap.core.embodiments import get_embodiment, register_embodiment
from ucap.world.envs import LayoutEnv, make_env
from ucap.world.expert import expert_plan, run_expert, shortest_plan

PICKUP, DROP, TOGGLE = 3, 4, 5


def _doors(env):
    return [obj for obj in env.grid.grid if obj is not None and obj.type == "door"]


def _snapshot(env):
    return (tuple(env.agent_pos), env.agent_dir, tuple(d.is_open for d in _doors(env)))


def _restore(env, snap, doors):
    env.agent_pos, env.agent_dir = snap[0], snap[1]
    if tuple(d.is_open for d in doors) != snap[2]:  # the env's cached grid code holds only while doors stay
        for door, is_open in zip(doors, snap[2]):
            door.is_open = is_open
        env._grid_code = None
    env.step_count = 0


def brute_force_length(env) -> int | None:
    """Shortest number of steps to success by BFS over real env steps.

    The world's objects stay put, as for the expert: no pickup or drop, and
    toggle only on doors (minigrid's toggle of a box destroys the box).
    """
    doors = _doors(env)
    actions = [a for a in env.embodiment.actions if a not in (PICKUP, DROP)]
    start = _snapshot(env)
    seen, queue = {start}, deque([(start, 0)])
    while queue:
        snap, depth = queue.popleft()
        for a in actions:
            _restore(env, snap, doors)
            front = env.grid.get(*env.front_pos)
            if a == TOGGLE and (front is None or front.type != "door"):
                continue
            _, _, terminated, _, info = env.step(a)
            if info["success"]:
                return depth + 1
            nxt = _snapshot(env)
            if nxt not in seen:
                seen.add(nxt)
                queue.append((nxt, depth + 1))
    return None


def execute(env, plan):
    info = {"success": False}
    for a in plan:
        _, _, terminated, truncated, info = env.step(a)
        if terminated or truncated:
            break
    return info["success"], env.step_count


@pytest.mark.parametrize("level,n_layouts", [("goto", 200), ("goto-distractor", 200),
                                             ("goto-distractor-large", 3)])
def test_expert_is_shortest_and_succeeds(level, n_layouts, paper_agent):
    env = make_env(level, paper_agent)
    for seed in range(n_layouts):
        env.reset(seed=seed)
        plan = expert_plan(env)
        env.reset(seed=seed)
        assert plan is not None
        assert len(plan) == brute_force_length(env), f"seed {seed}"
        env.reset(seed=seed)
        success, steps = execute(env, plan)
        assert success and steps == len(plan), f"seed {seed}"
        assert set(plan) <= env.embodiment.action_set


def test_expert_solves_the_maze_for_every_agent(paper_agent):
    report = run_expert("goto-distractor-large", paper_agent, episodes=50, seed=1000, min_length=0)
    assert report.episodes == 50 and report.successes == 50


def test_maze_needs_doors_opened_even_without_forward():
    # left_right (no forward) and all_diagonal must toggle doors to leave their room.
    for agent in ("left_right", "all_diagonal"):
        env = make_env("goto-distractor-large", agent)
        toggles = 0
        for seed in range(20):
            env.reset(seed=seed)
            plan = expert_plan(env)
            toggles += plan.count(5)
            env.reset(seed=seed)
            assert execute(env, plan)[0]
        assert toggles > 0


def test_expert_is_deterministic():
    env = make_env("goto-distractor-large", "dir8")
    plans = []
    for _ in range(2):
        env.reset(seed=7)
        plans.append(expert_plan(env))
    assert plans[0] == plans[1]


def test_expert_on_hand_built_layouts():
    # A closed door between the agent and the target: the plan toggles it.
    env = LayoutEnv("""
        WWWWWWW
        W>.D.AW
        WWWWWWW""", agent="standard", targets=[(5, 1)])
    env.reset()
    assert expert_plan(env) == [2, 5, 2, 2]
    # A locked door cannot be opened without a key: no plan.
    env = LayoutEnv("""
        WWWWWWW
        W>.L.AW
        WWWWWWW""", agent="standard", targets=[(5, 1)])
    env.reset()
    assert expert_plan(env) is None
    # Already facing the target: one step (done) is needed for BabyAI to report success.
    env = LayoutEnv("""
        WWWW
        W>AW
        WWWW""", agent="standard", targets=[(2, 1)])
    env.reset()
    assert expert_plan(env) == [6]


def test_corner_cutting_is_used_by_diagonal_agents():
    # The target room is reachable only by cutting the corner between walls (1,2) and (2,1).
    layout = """
        WWWWW
        W^W.W
        WW.AW
        WWWWW"""
    env = LayoutEnv(layout, agent="diagonal", targets=[(3, 2)])
    env.reset()
    plan = expert_plan(env)
    env.reset()
    assert plan is not None and 8 in plan and execute(env, plan)[0]
    # The standard agent cannot cut corners: no plan.
    env = LayoutEnv(layout, agent="standard", targets=[(3, 2)])
    env.reset()
    assert expert_plan(env) is None


def test_custom_embodiment_works_with_the_expert():
    knight = register_embodiment("test_strafer", ["right", "left_move_no_turn", "right_move_no_turn",
                                                  "backward", "toggle", "done"])
    assert get_embodiment("test_strafer") is knight
    env = make_env("goto-distractor", knight)
    for seed in range(30):
        env.reset(seed=seed)
        plan = expert_plan(env)
        env.reset(seed=seed)
        assert len(plan) == brute_force_length(env)
        env.reset(seed=seed)
        assert execute(env, plan)[0]
        assert set(plan) <= knight.action_set


def test_shortest_plan_accepts_raw_arrays():
    env = make_env("goto-distractor", "wsad")
    obs, _ = env.reset(seed=3)
    plan = shortest_plan(obs["image"], env.agent_pos, env.agent_dir, env.target_cells, "wsad")
    assert plan == expert_plan(env)
    assert isinstance(obs["image"], np.ndarray)


def test_run_expert_skips_short_episodes_deterministically():
    a = run_expert("goto", "dir8", episodes=20, seed=0, min_length=4)
    b = run_expert("goto", "dir8", episodes=20, seed=0, min_length=4)
    assert a.to_dict() == b.to_dict()
    assert min(a.lengths) >= 4 and a.skipped_short > 0
