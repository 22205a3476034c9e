"""The planner path is deterministic: the same plans from the same seed, the same report from a rerun."""

from __future__ import annotations

import numpy as np

from ucap.act.methods import build_method
from ucap.act.planner import Planner
from ucap.eval.evaluate import evaluate
from ucap.world.envs import make_env

LEVEL = "goto-distractor"


def _observations(agent: str, seeds):
    env = make_env(LEVEL, agent)
    obs = [env.reset(seed=s)[0] for s in seeds]
    return np.stack([o["image"] for o in obs]), [o["mission"] for o in obs]


def test_the_planner_samples_the_same_plans_from_the_same_seed():
    planner = Planner.load("pretrained:goto-distractor")
    frames, missions = _observations("wsad", range(3))
    plan = lambda seed: planner.plan(frames, missions, ["wsad"] * 3, sampler="dpmpp_2m", nfe=10, seed=seed)  # noqa
    first = plan(7)
    assert np.array_equal(first, plan(7))
    assert not np.array_equal(first, plan(8))  # the seed is the noise: another seed, other plans


def test_an_evaluation_rerun_gives_the_same_report():
    """UCAP as shipped (plans, learned dynamics, IVDs), twice over the same layouts: every episode alike."""
    def run():
        method = build_method(LEVEL, planner="pretrained:goto-distractor", ivd="pretrained:goto-distractor")
        report = evaluate(LEVEL, ["left_right"], method.make, method.name, episodes=2, split="val")
        return {agent: {k: v for k, v in result.items() if "second" not in k} for agent, result in
                report["results"].items()}

    assert run() == run()
