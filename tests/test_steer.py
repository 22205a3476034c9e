"""Winning back the plan's lost steps by learned means: ``--snap reach_cell`` (the plan's end cell, not its
heading) and ``--choose grounded`` (the candidate whose chain ends nearest the planner's grounded goal)."""

import numpy as np
import pytest
import torch

from ucap.act.methods import InferenceConfig, PlanningController, planner_frames
from ucap.act.snap import SNAPS, reach_plan
from ucap.act.steer import goal_distances, grounded_candidate
from ucap.core.embodiments import get_embodiment
from ucap.core.errors import UcapError
from ucap.core.grid import AGENT, EMPTY, WALL
from ucap.models.dynamics import TRUE_DYNAMICS
from ucap.world import frames
from ucap.world.envs import make_env

STANDARD = get_embodiment("standard")  # 0 left, 1 right, 2 forward; heading 0 is +x, 3 is -y


def _room(pose=(2, 2, 0)) -> np.ndarray:
    """An empty 8x8 room (walls around), the agent at ``pose``."""
    grid = np.zeros((8, 8, 3), dtype=np.uint8)
    grid[..., 0] = WALL
    grid[1:-1, 1:-1, 0] = EMPTY
    grid[pose[0], pose[1]] = (AGENT, 0, pose[2])
    return grid


def test_reach_cell_reaches_the_end_cell_without_the_extra_turn():
    current = _room((2, 2, 0))
    plan = np.stack([_room((3, 2, 0)), _room((4, 2, 0)), _room((4, 2, 3))])  # two steps east, then it faces -y
    by_pose = reach_plan(plan, current, STANDARD, TRUE_DYNAMICS)
    by_cell = SNAPS["reach_cell"].apply(plan, current, STANDARD, TRUE_DYNAMICS)
    assert [frames.pose_of(f) for f in by_pose] == [(3, 2, 0), (4, 2, 0), (4, 2, 3)]  # a turn spent on the heading
    assert [frames.pose_of(f) for f in by_cell] == [(3, 2, 0), (4, 2, 0), (4, 2, 0)]  # there, no turn


def test_reach_cell_keeps_the_heading_of_a_plan_that_ends_on_the_agents_own_cell():
    current = _room((2, 2, 0))
    plan = np.stack([_room((2, 2, 1))] * 3)  # a turn is all it asks (facing the goal, at the end)
    chain = SNAPS["reach_cell"].apply(plan, current, STANDARD, TRUE_DYNAMICS)
    assert frames.pose_of(chain[0]) == (2, 2, 1)


def test_goal_distances_count_the_actions_to_face_the_goal():
    dist = goal_distances(_room((2, 2, 0)), STANDARD, (5, 2), TRUE_DYNAMICS)
    assert dist[(4, 2, 0)] == 0 and dist[(2, 2, 0)] == 2 and dist[(2, 2, 2)] == 4  # two steps; two turns more


def test_the_chooser_picks_the_candidate_nearest_the_grounded_goal():
    current = _room((2, 2, 0))
    away = reach_plan(np.stack([_room((1, 2, 2))] * 3), current, STANDARD, TRUE_DYNAMICS)
    toward = reach_plan(np.stack([_room((4, 2, 0))] * 3), current, STANDARD, TRUE_DYNAMICS)
    broken = toward.copy()
    broken[-1][..., 0] = EMPTY  # no agent in its last frame
    candidates = np.stack([np.stack([away, broken, toward]), np.stack([toward, away, toward])])
    goals = np.array([(5, 2), (0, 2)])  # the second env's goal is behind the agent (the west wall)
    chosen = grounded_candidate(candidates, np.stack([current, current]), goals, STANDARD, TRUE_DYNAMICS)
    assert np.array_equal(chosen[0], toward) and np.array_equal(chosen[1], away)
    tied = grounded_candidate(np.stack([np.stack([toward, toward.copy()])]), current[None], goals[:1], STANDARD,
                              TRUE_DYNAMICS)
    assert np.array_equal(tied[0], toward)


class _GroundedProposer:
    """A grounded planner of horizon 1: its k-th candidate is the frame after action k % 3 (left, right,
    forward); its grounding picks cell ``goal``."""

    class config:
        horizon, route, goal_head, grid = 1, None, True, (8, 8)

    def __init__(self, goal):
        logits = torch.zeros(1, 8, 8)
        logits[0, goal[0], goal[1]] = 5.0
        self.goal = logits
        self.denoiser = type("D", (), {"net": type("N", (), {})()})()

    def plan(self, frames_, missions, agents, sampler, nfe, seed):
        self.denoiser.net.goal_logits = self.goal.repeat(len(frames_), 1, 1)
        return np.stack([frames.step_frame(f, k % 3)[None] for k, f in enumerate(frames_)])


class _TrueLabels:  # an "IVD" that labels a transition with the action that makes it
    def predict(self, before, after):
        return np.array([next(a for a in STANDARD.actions if (n := frames.step_frame(b, a)) is not None
                              and frames.same_ignoring_hidden(n, c)) for b, c in zip(before, after)])


@pytest.mark.parametrize("goal, action", [((5, 2), 2), ((2, 5), 1), ((2, 0), 0)])
def test_the_controller_runs_the_candidate_its_grounding_prefers(goal, action):
    inference = InferenceConfig(candidates=3, choose="grounded", snap="none", execute=1)
    source = planner_frames(_GroundedProposer(goal), inference)
    controller = PlanningController("ucap", source, {STANDARD.id: _TrueLabels()}, inference, TRUE_DYNAMICS)
    env = make_env("goto-distractor", "standard")
    obs = [{"image": _room((2, 2, 0)), "mission": "go to the red ball"}]
    controller.begin([env], obs)
    assert controller.act([env], obs, np.array([True]))[0] == action  # forward, turn right (+y), turn left (-y)


def test_grounded_choice_needs_a_grounding_stage():
    """Without one, the planner plans one candidate a replanning (it still acts; a note says so)."""
    class Plain:
        class config:
            horizon, route, goal_head = 1, None, False

    assert planner_frames(Plain(), InferenceConfig(candidates=1, choose="grounded")).candidates == 1
    assert planner_frames(Plain(), InferenceConfig(candidates=2, choose="grounded")).candidates == 1  # a note


class _FirstOrLeft:  # an "IVD" that labels a transition with an action that makes it, else turns left
    def predict(self, before, after):
        return np.array([next((a for a in STANDARD.actions if (n := frames.step_frame(b, a)) is not None
                               and frames.same_ignoring_hidden(n, c)), 0) for b, c in zip(before, after)])


def test_plans_run_as_sampled_are_scored_by_where_their_actions_lead():
    current = _room((2, 2, 0))
    teleport = np.stack([_room((4, 2, 0))] * 3)  # imagined at the goal at once: no action gets there
    walk = np.stack([_room((3, 2, 0)), _room((4, 2, 0)), _room((4, 2, 0))])
    candidates = np.stack([np.stack([teleport, walk])])
    goal = np.array([(5, 2)])
    by_frames = grounded_candidate(candidates, current[None], goal, STANDARD, TRUE_DYNAMICS)
    by_outcome = grounded_candidate(candidates, current[None], goal, STANDARD, TRUE_DYNAMICS, ivd=_FirstOrLeft())
    assert np.array_equal(by_frames[0], teleport) and np.array_equal(by_outcome[0], walk)


def _episode_frames(agent: str = "standard", seed: int = 5, steps: int = 12) -> list[np.ndarray]:
    """The frames of a random walk in one goto-distractor episode (one layout, the agent moving)."""
    env = make_env("goto-distractor", agent)
    obs, _ = env.reset(seed=seed)
    rng, out = np.random.default_rng(seed), [obs["image"]]
    actions = get_embodiment(agent).actions[:3]
    for _ in range(steps):
        obs, *_ = env.step(int(rng.choice(actions)))
        out.append(obs["image"])
    return out


def test_the_batched_frame_checks_agree_with_one_frame_at_a_time():
    rng = np.random.default_rng(0)
    grids = np.stack(_episode_frames())
    broken = np.repeat(grids, 8, 0)
    for frame in broken[1:]:  # codes out of range, extra or missing agents, bad states
        cells = rng.integers(0, 8, size=(int(rng.integers(1, 3)), 2))
        for x, y in cells:
            frame[x, y] = rng.integers(0, 12, size=3)
    stacked = broken.reshape(-1, 4, *broken.shape[1:])
    valid, poses = frames.valid_frames(stacked), frames.poses_of(stacked)
    assert valid.shape == stacked.shape[:2] and 0 < valid.mean() < 1  # both kinds present
    for k, frame in enumerate(broken):
        assert valid[k // 4, k % 4] == frames.is_valid(frame)
        if frames.is_valid(frame):
            assert tuple(poses[k // 4, k % 4]) == frames.pose_of(frame)


def test_remembered_goal_distances_and_snapped_chains_are_those_searched_afresh():
    """An episode's layout stays, so the grounded choice searches its distances once an episode, and snapping
    one grid's candidates searches each place they end once: the choices are exactly those of fresh searches."""
    from ucap.act.steer import GoalDistances
    from ucap.models.dynamics import LearnedDynamics

    rng = np.random.default_rng(1)
    for dynamics in (TRUE_DYNAMICS, LearnedDynamics.load("pretrained:goto-distractor")):
        remembered = GoalDistances(dynamics)
        walk = _episode_frames("no_right")
        for now in walk:
            goal = (int(rng.integers(1, 7)), int(rng.integers(1, 7)))
            assert remembered(now, get_embodiment("no_right"), goal) == goal_distances(
                now, get_embodiment("no_right"), goal, dynamics)
        assert len(remembered.memo) <= len(walk)
        plans = np.stack([np.stack([walk[j], walk[j + 1], walk[j + 2]]) for j in rng.integers(0, 10, size=8)])
        current = np.repeat(walk[0][None], len(plans), 0)
        for snap in ("reach", "reach_cell"):
            memo: dict = {}
            shared = [SNAPS[snap].apply(p, c, STANDARD, dynamics, memo=memo) for p, c in zip(plans, current)]
            fresh = [SNAPS[snap].apply(p, c, STANDARD, dynamics) for p, c in zip(plans, current)]
            assert all(np.array_equal(a, b) for a, b in zip(shared, fresh)) and len(memo) <= len(plans)
