"""Candidate plans: several plans per replanning; the one most of them agree on, or the one the planner's
learned route map rates nearest, runs."""

import numpy as np
import pytest

from ucap.act.methods import InferenceConfig, PlanningController, planner_frames
from ucap.act.steer import nearest_candidate, voted_candidate
from ucap.core.embodiments import get_embodiment
from ucap.core.errors import UcapError
from ucap.core.grid import EMPTY
from ucap.world import frames
from ucap.world.envs import make_env


def _frame_after(frame, action):
    return frames.step_frame(frame, action)


def test_the_candidate_nearest_by_the_route_map_is_chosen():
    obs, _ = make_env("goto-distractor", "standard").reset(seed=0)
    grid = obs["image"]
    (ax, ay), = frames.agent_cells(grid)
    far = np.full(grid.shape[:2], 9.0)
    near = far.copy()
    near[ax, ay] = 1.0
    stay = np.stack([grid, grid])  # two frames, the agent where it is
    moved = np.stack([grid, grid])
    moved[1, ax, ay], moved[1, 1, 1] = grid[1, 1], grid[ax, ay]  # it ends in the top-left cell
    broken = stay.copy()
    broken[1][broken[1][..., 0] == grid[ax, ay, 0]] = (EMPTY, 0, 0)  # no agent in the last frame
    far_corner = far.copy()
    far_corner[1, 1] = 0.0
    candidates = np.stack([np.stack([broken, stay, moved]), np.stack([stay, moved, broken])])
    chosen = nearest_candidate(candidates, np.stack([near, far_corner]))
    assert np.array_equal(chosen[0], stay)     # nearest by its mean over frames; a frame without agent is too far
    assert np.array_equal(chosen[1], moved)
    tied = nearest_candidate(np.stack([np.stack([moved, stay])]), far[None])
    assert np.array_equal(tied[0], moved)      # ties go to the earlier candidate


class _Proposer:
    """A route planner of horizon 1 whose k-th candidate for an env is the frame after the standard agent's
    action k % 3 (left, right, forward), and whose route map rates only the cell ahead of the agent near."""

    class config:
        horizon, route, goal_head = 1, "input", False

    def __init__(self):
        self.frames = None

    def plan(self, frames, missions, agents, sampler, nfe, seed):
        self.frames = frames
        return np.stack([_frame_after(f, k % 3)[None] for k, f in enumerate(frames)])

    def distances(self):
        maps = np.full(self.frames.shape[:3], 5.0)
        for m, frame in zip(maps, self.frames):
            ahead = frames.agent_cells(_frame_after(frame, 2))[0]
            m[tuple(ahead)] = 0.0
        return maps


class _TrueLabels:  # an "IVD" that labels a transition with the action that makes it
    def __init__(self, emb):
        self.emb = emb

    def predict(self, before, after):
        return np.array([next(a for a in self.emb.actions if (n := frames.step_frame(b, a)) is not None
                              and frames.same_ignoring_hidden(n, c)) for b, c in zip(before, after)])


def test_the_controller_runs_the_chosen_candidate():
    envs, obs = [], []
    for seed in range(40):  # one agent that can step forward, one facing a wall (every candidate ties)
        env = make_env("goto-distractor", "standard")
        o = env.reset(seed=seed)[0]
        moves = not np.array_equal(_frame_after(o["image"], 2), o["image"])
        if moves != (len(envs) == 1) and len(envs) < 2:
            envs.append(env)
            obs.append(o)
    assert len(envs) == 2
    inference = InferenceConfig(candidates=3, choose="route", snap="none", execute=1)
    proposer = _Proposer()
    controller = PlanningController("ucap", planner_frames(proposer, inference),
                                    {0: _TrueLabels(get_embodiment("standard"))}, inference)
    controller.begin(envs, obs)
    assert controller.act(envs, obs, np.ones(2, dtype=bool)).tolist() == [2, 0]  # forward; a tie: left
    assert len(proposer.frames) == 6 and controller.diagnostics.planned == 2  # 3 candidates each, one kept


def test_candidates_need_a_planner_with_a_route_map():
    class Plain(_Proposer):
        class config:
            horizon, route, goal_head = 1, "none", False

    planner_frames(Plain(), InferenceConfig(candidates=1, choose="route"))  # one plan needs no route map
    planner_frames(Plain(), InferenceConfig(candidates=2, choose="vote"))  # nor does a vote
    with pytest.raises(UcapError, match="route input"):
        planner_frames(Plain(), InferenceConfig(candidates=2, choose="route"))
    with pytest.raises(UcapError, match="choose"):
        InferenceConfig(choose="best")
    with pytest.raises(UcapError, match="candidates"):
        InferenceConfig(candidates=0)


def test_the_vote_runs_what_most_candidates_would_execute():
    a, b, c = (np.full((2, 3, 3, 3), v, np.uint8) for v in (1, 2, 3))
    b_then_a = np.stack([b[0], a[1]])  # b's first frame, a's second
    candidates = np.stack([np.stack([a, b, b_then_a, c])])
    assert np.array_equal(voted_candidate(candidates, executed=1)[0], b)         # b's first frame: 2 of 4
    assert np.array_equal(voted_candidate(candidates, executed=2)[0], a)         # all differ: the first
    assert np.array_equal(voted_candidate(np.stack([np.stack([c, a, a, c])]), executed=2)[0], c)  # a tie: the first


def test_the_controller_votes_over_its_candidates():
    env = make_env("goto-distractor", "standard")
    obs = [env.reset(seed=0)[0]]
    inference = InferenceConfig(candidates=3, choose="vote", snap="none", execute=1)

    class TwoRights(_Proposer):  # candidates: left, right, right
        def plan(self, frames, missions, agents, sampler, nfe, seed):
            return np.stack([_frame_after(f, min(k % 3, 1))[None] for k, f in enumerate(frames)])

    controller = PlanningController("ucap", planner_frames(TwoRights(), inference),
                                    {0: _TrueLabels(get_embodiment("standard"))}, inference)
    controller.begin([env], obs)
    assert controller.act([env], obs, np.ones(1, dtype=bool)).tolist() == [1]


def test_the_default_grounded_choice_plans_one_candidate_without_a_grounding_stage(capsys):
    """The default (4 candidates chosen by the planner's grounding) still acts with a planner trained without
    a grounding stage: one plan a replanning, and one note saying so."""
    class Plain(_Proposer):
        class config:
            horizon, route, goal_head = 1, "none", False

    source = planner_frames(Plain(), InferenceConfig())
    assert InferenceConfig().candidates == 4 and source.candidates == 1
    assert "has none" in capsys.readouterr().err
