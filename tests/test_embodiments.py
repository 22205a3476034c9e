"""The embodiment registry: lookups, action-space vectors, custom agents, errors."""

import numpy as np
import pytest

from ucap.embodiments import (
    NUM_PRIMITIVES,
    PRIMITIVES,
    all_embodiments,
    get_embodiment,
    parse_agents,
    primitive,
    register_embodiment,
)
from ucap.envs import make_env
from ucap.errors import UcapError


def test_primitive_table():
    assert NUM_PRIMITIVES == 19
    assert [p.id for p in PRIMITIVES] == list(range(19))
    assert primitive("turn_around").id == 13 and primitive(18).name == "backward"


def test_agents_by_name_or_id():
    names = ["standard", "no_left", "no_right", "diagonal", "wsad", "dir8", "left_right", "all_diagonal", "all"]
    for i, name in enumerate(names):
        assert get_embodiment(i) is get_embodiment(name) is get_embodiment(str(i))
    assert get_embodiment("union").id == 8
    assert [e.id for e in parse_agents("all")] == list(range(8))
    assert [e.name for e in parse_agents("wsad,7")] == ["wsad", "all_diagonal"]


def test_action_vector():
    vec = get_embodiment("dir8").action_vector()
    assert vec.shape == (19,) and vec.dtype == np.float32
    assert set(np.flatnonzero(vec)) == {17, 18, 16, 2, 14, 15, 8, 7, 1, 3, 4, 5, 6}
    assert get_embodiment("all").action_vector().sum() == 19


def test_navigation_actions_give_example_lengths():
    # REFERENCE.md: example trajectories have 1 + (#moves and turns) frames: 4, 3, 3, 6, 5, 10, 4, 7.
    lengths = [1 + len(get_embodiment(i).navigation_actions) for i in range(8)]
    assert lengths == [4, 3, 3, 6, 5, 10, 4, 7]


def test_custom_embodiment_end_to_end():
    emb = register_embodiment("test_crab", ["left_move_no_turn", "right_move_no_turn", "right", "toggle"])
    assert emb.id == max(e.id for e in all_embodiments())
    assert emb.action_vector().sum() == 4
    env = make_env("goto", "test_crab")
    env.reset(seed=0)
    before = (env.agent_pos, env.agent_dir)
    _, _, _, _, info = env.step(2)  # forward is not a crab move
    assert not info["legal"] and (env.agent_pos, env.agent_dir) == before
    # Registering the same definition again is harmless; a different one under the same name is not.
    assert register_embodiment("test_crab", [16, 17, 1, 5]) is emb
    with pytest.raises(UcapError, match="already registered"):
        register_embodiment("test_crab", [16, 17])


@pytest.mark.parametrize("actions,message", [(["teleport"], "unknown primitive"), ([42], "unknown primitive"),
                                             ([], "at least one"), ([1, 1], "twice")])
def test_bad_custom_embodiments(actions, message):
    with pytest.raises(UcapError, match=message):
        register_embodiment("test_bad", actions)


def test_bad_names_and_ids():
    with pytest.raises(UcapError):
        register_embodiment("12", [1])
    with pytest.raises(UcapError, match="taken"):
        register_embodiment("test_clash", [1], id=0)
    with pytest.raises(UcapError, match="unknown agent id"):
        get_embodiment(99)
