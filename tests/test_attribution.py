"""Attribution of lost episodes (ucap.act.trace, benchmarks/attribution.py): the stage rule on constructed steps,
the episode rule, and a trace of real episodes that changes nothing the agent does."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from ucap.act.trace import after_step, classify, distances, stage_error, step_record
from ucap.core.embodiments import get_embodiment
from ucap.core.grid import AGENT, BALL, EMPTY, WALL
from ucap.eval.evaluate import evaluate
from ucap.models.dynamics import TRUE_DYNAMICS

spec = importlib.util.spec_from_file_location("attribution",
                                              Path(__file__).parents[1] / "benchmarks" / "attribution.py")
attribution = importlib.util.module_from_spec(spec)
spec.loader.exec_module(attribution)

STANDARD = get_embodiment("standard")  # left 0, right 1, forward 2
GOAL = (5, 2)
LEFT, RIGHT, FORWARD = 0, 1, 2


def frame(x: int, y: int, d: int) -> np.ndarray:
    """An 8x8 room, a ball at GOAL, the agent at (x, y) facing d (0 east, 1 south)."""
    out = np.zeros((8, 8, 3), dtype=np.uint8)
    out[..., 0] = WALL
    out[1:7, 1:7, 0] = EMPTY
    out[GOAL] = (BALL, 0, 0)
    out[x, y] = (AGENT, 0, d)
    return out


START = frame(2, 2, 0)  # two forwards from facing the ball
AHEAD = frame(3, 2, 0)


def record(plan_end, snapped_first, true_first=None, action=FORWARD, found=True, grounded=GOAL):
    plan = np.stack([AHEAD, plan_end, plan_end])
    snapped = np.stack([snapped_first] * 3)
    true = np.stack([AHEAD if true_first is None else true_first] * 3)
    return step_record(START, plan, snapped, true, action, STANDARD, GOAL, TRUE_DYNAMICS, found, grounded)


def test_true_distance_counts_the_agents_own_actions_to_face_the_goal():
    d = distances(START, STANDARD, GOAL)
    assert d[(2, 2, 0)] == 2 and d[(4, 2, 0)] == 0 and d[(2, 2, 1)] == 3
    assert distances(START, get_embodiment("wsad"), GOAL)[(2, 2, 0)] == 2


def test_each_stage_is_blamed_where_it_first_went_wrong():
    assert stage_error(record(frame(4, 2, 0), AHEAD)) == (None, "")  # all right
    assert record(frame(4, 2, 0), AHEAD)["plan_end_faces"] == "goal"
    assert record(frame(1, 2, 2), AHEAD)["plan_end_faces"] == "a wall"
    assert stage_error(record(frame(2, 2, 1), AHEAD)) == ("plan", "the plan ends no nearer")
    assert stage_error(record(START, AHEAD))[1] == "the plan stays"
    assert stage_error(record(frame(3, 3, 0), AHEAD)) == ("plan", "the plan ends no nearer")
    assert stage_error(record(frame(4, 2, 0), AHEAD, grounded=(5, 5))) == (None, "")  # on course: no error
    assert stage_error(record(frame(2, 2, 1), AHEAD, grounded=(5, 5)))[1] == "the grounding moved to another cell"
    # on course, snapped the wrong way: the true dynamics would have stepped nearer -> the learned misled it
    assert stage_error(record(frame(4, 2, 0), frame(2, 2, 1))) == ("dynamics", "the learned dynamics misled snapping")
    assert stage_error(record(frame(4, 2, 0), frame(2, 2, 1), frame(2, 2, 1), found=False)) == (
        "snap", "no chain found")
    assert stage_error(record(frame(4, 2, 0), frame(2, 2, 1), frame(2, 2, 1))) == ("snap", "the wrong chain")
    # a nearer first frame no action makes (moved and turned at once)
    assert stage_error(record(frame(4, 2, 0), frame(4, 2, 1))) == ("dynamics",
                                                                   "no action makes the chain's first frame")
    assert stage_error(record(frame(4, 2, 0), AHEAD, action=LEFT)) == ("ivd", "labelled 0, the chain needs [2]")


def test_after_acting_the_step_is_judged_by_the_real_frame():
    rec = after_step(record(frame(4, 2, 0), AHEAD), START, AHEAD, STANDARD, GOAL, TRUE_DYNAMICS)
    assert rec["progress"] and rec["dynamics_right"] and rec["error"] is None
    rec = after_step(record(frame(4, 2, 0), AHEAD, action=LEFT), START, frame(2, 2, 3), STANDARD, GOAL,
                     TRUE_DYNAMICS)
    assert not rec["progress"] and rec["dynamics_right"] and rec["error"] == "ivd"


def step(progress: bool, error: str | None = None) -> dict:
    return {"progress": progress, "error": error, "why": error or ""}


def test_a_lost_episode_is_blamed_on_its_first_wasted_step():
    assert classify([step(False, "plan")], True) == {"stage": None}
    verdict = classify([step(True, "plan"), step(False, "ivd"), step(False, "plan"), step(True)], False)
    assert verdict["stage"] == "ivd" and verdict["first_wasted_step"] == 1  # a harmless plan error is not blamed
    assert verdict["wasted"] == 2 and verdict["waste_by_stage"] == {"ivd": 1, "plan": 1}
    assert not verdict["ended_progressing"]
    assert classify([step(True)] * 4, False)["stage"] == "budget"
    assert classify([step(True)] * 4, False)["ended_progressing"]
    assert classify([step(False)], False)["stage"] == "unexplained"


def ucap_method():
    """A fresh UCAP method (its plans' noise follows the plans it has sampled: a fresh one for each comparison)."""
    from ucap.act.methods import build_method, get_inference

    return build_method("goto-distractor", planner="pretrained:goto-distractor",
                        inference=get_inference("efficient", "goto-distractor"))


@pytest.fixture(scope="module")
def methods():
    return ucap_method()


def test_tracing_real_episodes_changes_nothing_and_explains_every_wasted_step():
    from ucap.world.seeds import split_seeds

    agents = ["left_right"]  # (it loses one of these 4 episodes)
    seeds = split_seeds("goto-distractor", "val", 4)
    traced = ucap_method()
    rows = [attribution.attribute("goto-distractor", "named", a, traced, seeds, 18, "auto")[0] for a in agents]
    plain = ucap_method()
    report = evaluate("goto-distractor", agents, plain.make, plain.name, episodes=4, split="val")
    assert [r["ucap"] for r in rows] == [report["results"][a]["success_rate"] for a in agents]
    for row in rows:
        assert row["labeller"] == "ivd" and row["steps_traced"] > 0
        assert row["unexplained_wasted_all_steps"] == 0 and row["unexplained"] == 0
        assert row["lost"] == sum(row[s] for s in attribution.BLAMED)


def test_without_an_ivd_the_dynamics_labeller_reads_the_other_stages(methods):
    from ucap.world.seeds import split_seeds

    agent = attribution.agent_groups("goto-distractor", "zeroshot")[2][1]  # wsad_diagonal: no IVD shipped
    row, _ = attribution.attribute("goto-distractor", "zeroshot", agent, methods,
                                   split_seeds("goto-distractor", "val", 3), 18, "auto")
    assert row["labeller"] == "dynamics" and row["ivd_errors_all_steps"] == 0


def test_the_grounding_read_from_a_plan_is_the_grounding_stages_own(methods):
    from ucap.act.ceiling import grounded_cells
    from ucap.act.trace import last_grounding
    from ucap.world.envs import make_env
    from ucap.world.seeds import split_seeds

    planner = methods.make().source.planner
    envs = [make_env("goto-distractor", "dir8") for _ in range(5)]
    obs = [env.reset(seed=s)[0] for env, s in zip(envs, split_seeds("goto-distractor", "val", 5))]
    frames, missions = np.stack([o["image"] for o in obs]), [o["mission"] for o in obs]
    agents = [envs[0].unwrapped.embodiment] * 5
    expected = grounded_cells(planner, frames, missions, agents)
    planner.plan(np.repeat(frames, 2, 0), [m for m in missions for _ in range(2)], agents * 2, sampler="dpmpp_2m",
                 nfe=1)
    assert np.array_equal(last_grounding(planner, candidates=2), expected)
    assert all(tuple(c) in env.unwrapped.target_cells for c, env in zip(expected, envs))  # (these layouts)
