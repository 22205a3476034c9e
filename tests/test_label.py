"""The learned dynamics as an IVD (``--label dynamics``): the action it says makes a transition, else the IVD's."""

import numpy as np

from ucap.act.label import DynamicsLabeller
from ucap.act.methods import InferenceConfig, build_method
from ucap.core.embodiments import get_embodiment, primitive
from ucap.core.grid import DONE
from ucap.eval.evaluate import evaluate
from ucap.models.dynamics import TRUE_DYNAMICS
from ucap.world.envs import make_env


class _Always:  # an "IVD" that labels every transition with one action
    def __init__(self, action):
        self.action, self.calls = action, 0

    def predict(self, before, after):
        self.calls += len(before)
        return np.full(len(before), self.action)


def test_it_labels_what_the_dynamics_say_and_asks_the_ivd_only_where_no_action_makes_the_transition():
    agent = get_embodiment("wsad")
    obs, _ = make_env("goto-distractor", "wsad").reset(seed=3)
    now = obs["image"]
    moves = {a: TRUE_DYNAMICS.successor(now, a) for a in agent.actions}
    action, after = next((a, f) for a, f in moves.items() if f is not None and not np.array_equal(f, now)
                         and a != primitive("done").id)
    fallback = _Always(primitive("pickup").id)
    labels = DynamicsLabeller(agent, TRUE_DYNAMICS, fallback).predict(np.stack([now, now]), np.stack([after, now * 0]))
    assert labels[0] == action and labels[1] == fallback.action and fallback.calls == 1  # an impossible frame: the IVD
    assert DynamicsLabeller(agent, TRUE_DYNAMICS).predict(now[None], (now * 0)[None]).tolist() == [DONE]


def test_an_agent_without_an_ivd_acts_when_the_dynamics_label_its_steps():
    """wsad_diagonal: no IVD was trained on its action set, and the pretrained set has no universal IVD; the
    learned dynamics know each of its primitives from the training agents, so they label its steps."""
    from ucap.experiments.zeroshot import new_agents

    new_agents()
    method = build_method("goto-distractor", planner="pretrained:goto-distractor",
                          inference=InferenceConfig(label="dynamics"))
    report = evaluate("goto-distractor", ["wsad_diagonal"], method.make, method.name, episodes=4, split="val")
    assert report["results"]["wsad_diagonal"]["success_rate"] >= 0.75


def test_auto_labels_with_an_agents_own_ivd_and_with_the_dynamics_where_it_has_none():
    from ucap.act.methods import PlanningController, oracle_frames
    from ucap.models.ivd import AnyAgentIVDs

    standard, wsad = get_embodiment("standard"), get_embodiment("wsad")
    own, universal = _Always(primitive("left").id), _Always(primitive("pickup").id)
    universal.for_agent = lambda agent_id: universal
    envs = [make_env("goto-distractor", "standard")]
    obs = [envs[0].reset(seed=0)[0]]
    for ivds in ({standard.id: own}, AnyAgentIVDs(universal, {standard.id: own})):
        controller = PlanningController("ucap", oracle_frames(), ivds, InferenceConfig(label="auto"), TRUE_DYNAMICS)
        controller.begin(envs, obs)
        assert controller.ivd is own  # its own IVD
        other = [make_env("goto-distractor", "wsad")]
        controller.begin(other, [other[0].reset(seed=0)[0]])
        assert isinstance(controller.ivd, DynamicsLabeller) and controller.ivd.embodiment == wsad
        assert controller.ivd.fallback is (universal if isinstance(ivds, AnyAgentIVDs) else None)
