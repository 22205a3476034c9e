"""The fully learned ceiling (``--learned-path``, ucap.act.ceiling): learned grounding + the shortest path on the
learned dynamics, labelled learned, and what it does on real episodes with the shipped models."""

from __future__ import annotations

import json
from collections import deque

import numpy as np
import pytest
from conftest import run_main

from ucap.act.ceiling import LearnedPathController, faces, learned_path
from ucap.act.methods import InferenceConfig, build_method
from ucap.core.embodiments import get_embodiment
from ucap.core.errors import UcapError
from ucap.eval.evaluate import evaluate
from ucap.models.dynamics import TRUE_DYNAMICS
from ucap.world.envs import make_env
from ucap.world.expert import shortest_plan
from ucap.world.seeds import split_seeds

LEVEL = "goto-distractor"
PRETRAINED = "pretrained:goto-distractor"


@pytest.fixture(scope="module")
def method():
    return build_method(LEVEL, planner=PRETRAINED, learned_path=True)


def test_it_is_learned_knowledge_not_ucap_and_not_the_oracle(method):
    assert method.name == "learned-path"
    assert method.config["knowledge"] == "learned" and method.config["dynamics"] == "learned"
    assert method.dynamics is not None and method.dynamics.name == "learned"
    with pytest.raises(UcapError, match="give --planner"):
        build_method(LEVEL, learned_path=True)
    with pytest.raises(UcapError, match="--grounded-path"):  # on the true dynamics it is the oracle row
        build_method(LEVEL, planner=PRETRAINED, learned_path=True, inference=InferenceConfig(dynamics="true"))
    with pytest.raises(UcapError, match="choose one method"):
        build_method(LEVEL, planner=PRETRAINED, learned_path=True, grounded_path=True)


def test_it_solves_real_validation_episodes_with_the_shipped_models(method):
    report = evaluate(LEVEL, ["standard", "wsad", "left_right"], method.make, method.name, episodes=8, split="val")
    assert all(r["success_rate"] >= 0.85 for r in report["results"].values()), report["results"]


def test_on_the_true_table_its_search_is_as_short_as_the_experts():
    for agent in ("standard", "wsad", "dir8"):
        emb = get_embodiment(agent)
        for seed in split_seeds(LEVEL, "val", 4):
            env = make_env(LEVEL, emb)
            frame = env.reset(seed=seed)[0]["image"]
            base = env.unwrapped
            goal = base.target_cells[0]
            chain = learned_path(frame, goal, emb, TRUE_DYNAMICS)
            expert = shortest_plan(base.gen_obs()["image"], base.agent_pos, base.agent_dir, [goal], emb)
            assert chain is not None and len(chain) == len(expert)
            assert faces(chain[-1][1], goal) if chain else faces(frame, goal)
            for action, predicted in chain:  # the true table predicts every frame it walks through
                frame = env.step(action)[0]["image"]
                assert np.array_equal(frame, predicted)


class SwapsTurns:
    """The true table with left and right swapped while ``lying``: a model wrong about the turns."""

    name = "learned"
    lying = True

    def successor(self, frame, action):
        return TRUE_DYNAMICS.successor(frame, {0: 1, 1: 0}.get(action, action) if self.lying else action)


def test_a_wrong_prediction_costs_a_replan_not_the_episode():
    emb = get_embodiment("standard")
    env = make_env(LEVEL, emb)
    for seed in split_seeds(LEVEL, "val", 32):  # an episode whose shortest path starts with a turn
        obs = env.reset(seed=seed)[0]
        base = env.unwrapped
        goal = tuple(base.target_cells[0])
        if (shortest_plan(base.gen_obs()["image"], base.agent_pos, base.agent_dir, [goal], emb) or [2])[0] in (0, 1):
            break
    dynamics = SwapsTurns()
    controller = LearnedPathController(None, dynamics)
    controller.goals, controller.queues = [goal], [deque()]
    first = int(controller.act([env], [obs], np.array([True]))[0])
    dynamics.lying = False  # the model's first chain turned the wrong way: the real frame is not the predicted one
    obs, _, terminated, _, info = env.step(first)
    for _ in range(30):
        if terminated:
            break
        obs, _, terminated, truncated, info = env.step(int(controller.act([env], [obs], np.array([True]))[0]))
    assert first in (0, 1) and terminated and info["success"]


def test_the_command_line_runs_it_and_says_what_it_knows():
    out = run_main(["evaluate", "--level", LEVEL, "--learned-path", "--planner", PRETRAINED, "--agent", "standard",
                    "--episodes", "2", "--split", "val", "--json", "--quiet"])
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert report["method"] == "learned-path" and report["config"]["knowledge"] == "learned"
