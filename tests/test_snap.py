"""Snapping on plans no planner would make: whatever the plan, every snapped step is one legal action."""

from __future__ import annotations

import numpy as np
import pytest

from ucap.act.snap import SNAPS, snap_plans
from ucap.core.embodiments import get_embodiment
from ucap.core.grid import AGENT
from ucap.models.dynamics import TRUE_DYNAMICS
from ucap.world.envs import make_env
from ucap.world.frames import agent_cells, is_valid, same_ignoring_hidden, static_layout_kept, under_agent


def _teleporting_plan(current: np.ndarray, enterable: np.ndarray, rng, horizon: int = 3) -> np.ndarray:
    """Frames whose agent jumps to random enterable cells with random headings, or whose codes are noise."""
    (x, y), = agent_cells(current)
    floor = current.copy()
    floor[x, y] = under_agent(current, x, y)
    cells = np.argwhere(enterable)
    plan = []
    for _ in range(horizon):
        if rng.random() < 0.2:  # not a grid at all
            plan.append(rng.integers(0, 12, size=current.shape, dtype=np.uint8))
            continue
        frame = floor.copy()
        cx, cy = cells[rng.integers(len(cells))]
        frame[cx, cy] = (AGENT, 0, rng.integers(4))
        plan.append(frame)
    return np.stack(plan)


@pytest.mark.parametrize("snap", ["feasible", "reach", "reach_cell"])
@pytest.mark.parametrize("level", ["goto-distractor", "goto-distractor-large"])
def test_every_snapped_step_is_a_legal_action_of_the_agent_and_the_env_agrees(level, snap, paper_agent):
    emb, rng = get_embodiment(paper_agent), np.random.default_rng(paper_agent)
    env = make_env(level, emb)
    checked = 0
    for seed in range(4):
        obs, _ = env.reset(seed=seed)
        current = obs["image"]
        plan = _teleporting_plan(current, TRUE_DYNAMICS.enterable(current), rng)
        snapped = snap_plans(plan[None], current[None], snap, emb, TRUE_DYNAMICS)[0]
        before = current
        for after in snapped:
            if np.array_equal(after, before):  # padding after the chain's end, or a blocked move
                continue
            actions = [a for a in emb.actions
                       if (nxt := TRUE_DYNAMICS.successor(before, a)) is not None and same_ignoring_hidden(nxt, after)]
            assert actions, (seed, "a snapped step no action of the agent makes")
            obs = env.step(actions[0])[0]  # the real env goes there too
            assert same_ignoring_hidden(obs["image"], after), (seed, actions[0])
            before, checked = obs["image"], checked + 1
    assert checked > 0


def test_project_makes_every_frame_a_valid_grid_of_the_current_layout(paper_agent):
    """``project`` promises less: each frame alone becomes a grid the agent could be in (not one action away)."""
    emb, rng = get_embodiment(paper_agent), np.random.default_rng(paper_agent)
    env = make_env("goto-distractor", emb)
    for seed in range(4):
        current = env.reset(seed=seed)[0]["image"]
        plan = _teleporting_plan(current, TRUE_DYNAMICS.enterable(current), rng)
        for frame in snap_plans(plan[None], current[None], "project", emb, TRUE_DYNAMICS)[0]:
            assert is_valid(frame) and static_layout_kept(frame, current)
    assert set(SNAPS) == {"none", "project", "feasible", "reach", "reach_cell"}
