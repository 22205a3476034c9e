"""benchmarks/diagnose_failures.py: the failure diagnosis that issue 17's maze design starts from."""

import importlib.util
from pathlib import Path

import numpy as np

from ucap.act.methods import ExpertController

spec = importlib.util.spec_from_file_location(
    "diagnose_failures", Path(__file__).parents[1] / "benchmarks" / "diagnose_failures.py")
diagnose_failures = importlib.util.module_from_spec(spec)
spec.loader.exec_module(diagnose_failures)


class Spinner:
    """Turns left forever: every episode runs out of budget without leaving its cell."""

    diagnostics = None

    def begin(self, envs, obs):
        pass

    def act(self, envs, obs, active):
        return np.zeros(len(envs), dtype=int)  # primitive 0: turn left


def test_the_expert_never_fails_and_every_step_is_optimal():
    r = diagnose_failures.diagnose("goto-distractor-large", "standard", ExpertController, episodes=4)
    assert r["success_rate"] == 1.0 and r["failures"] == 0
    assert r["step_distance_change"] == {"-1": 1.0}


def test_a_spinning_agent_fails_by_turning_in_place():
    r = diagnose_failures.diagnose("goto-distractor", "standard", Spinner, episodes=6)
    assert r["failures"] >= 5  # an episode can start one turn away from facing its target
    assert r["failure_endings"]["stuck, turning"] == 1.0


def test_endings_are_judged_on_the_last_steps():
    step = lambda pos, facing="other", distance=5.0, action="move": {"pos": pos, "facing": facing,
                                                                     "distance": distance, "action": action}
    walking_in = [step((i, 1), distance=10.0 - i) for i in range(8)]
    assert diagnose_failures.ending(walking_in, window=4) == "heading to the target"
    at_door = [step((i, 1)) for i in range(4)] + [step((4, 1), "closed door"), step((5, 1), "closed door")]
    assert diagnose_failures.ending(at_door, window=4) == "at a closed door"
    at_object = [step((i % 2, 1), "object") for i in range(6)]
    assert diagnose_failures.ending(at_object, window=4) == "at a wrong object"
    back_and_forth = [step((i % 2, 1)) for i in range(6)]
    assert diagnose_failures.ending(back_and_forth, window=4) == "back and forth"
    in_circles = [step((i % 3, i % 2)) for i in range(6)]
    assert diagnose_failures.ending(in_circles, window=4) == "wandering"
    into_a_wall = [step((1, 1)) for _ in range(6)]
    assert diagnose_failures.ending(into_a_wall, window=4) == "stuck, moving into a wall"
    toggling = [step((1, 1), action="interaction") for _ in range(6)]
    assert diagnose_failures.ending(toggling, window=4) == "stuck, interacting"
