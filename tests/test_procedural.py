"""Procedural embodiments: random action spaces that solve the level, never a held-out agent's, the same
agent whatever the draw; and the procedural-train pool beside the paper's."""

import pytest

from ucap.core.embodiments import get_embodiment
from ucap.data.presets import build_preset, dataset_path, preset_sizes
from ucap.data.store import open_dataset
from ucap.world.procedural import INTERACTIONS, NAVIGATION, draw_embodiments, set_id, set_name, solves

LEVEL = "goto-distractor"


def test_draws_are_deterministic_distinct_and_solve_the_level(fresh_registry):
    first = draw_embodiments(LEVEL, 6, seed=3)
    fresh_registry()  # a new process draws the same agents, with the same names and ids
    again = draw_embodiments(LEVEL, 6, seed=3)
    assert [(e.id, e.name, e.actions) for e in first] == [(e.id, e.name, e.actions) for e in again]
    assert len({e.action_set for e in first}) == 6 and len({e.id for e in first}) == 6
    for emb in first:
        moves = [a for a in emb.actions if a not in INTERACTIONS]
        assert emb.actions[-4:] == INTERACTIONS and 2 <= len(moves) <= 8 and set(moves) <= set(NAVIGATION)
        assert get_embodiment(emb.name) == emb and emb.id >= 1000  # registered, past the user ids
        assert emb.name == set_name(emb.actions) and emb.id == set_id(reversed(emb.actions))  # named by the set
        assert solves(LEVEL, emb, layouts=8)
    assert [e.actions for e in draw_embodiments(LEVEL, 6, seed=4)] != [e.actions for e in first]


def test_an_agent_that_cannot_reach_objects_is_never_drawn():
    from ucap.core.embodiments import Embodiment

    turner = Embodiment(id=set_id((0, 1)), name=set_name((0, 1)), actions=(0, 1, *INTERACTIONS))
    assert not solves(LEVEL, turner, layouts=4)


def test_held_out_action_sets_are_never_drawn(monkeypatch):
    """With the sizes of left_right's moves only, and left_right excluded, its set never comes up."""
    from ucap.world import procedural

    left_right = get_embodiment("left_right")
    monkeypatch.setattr(procedural, "NAVIGATION", tuple(a for a in left_right.actions if a not in INTERACTIONS)
                        + (0, 2))
    monkeypatch.setattr(procedural, "SIZES", range(3, 4))
    drawn = draw_embodiments(LEVEL, 4, seed=0, exclude=["left_right"])
    assert left_right.action_set | set(INTERACTIONS) not in {e.action_set for e in drawn}
    with pytest.raises(Exception, match="drew only"):  # 10 sets of 3 of 5 moves: not 20 that solve the level
        draw_embodiments(LEVEL, 20, seed=0, exclude=["left_right"])


def test_procedural_pool_has_the_pooled_size_and_the_training_agents_prefixes(tmp_path, fresh_registry):
    paths = build_preset("smoke", LEVEL, tmp_path, workers=1, train_agents=(0, 1), heldout_agents=(6,))
    sizes = preset_sizes("smoke", LEVEL)
    pool = open_dataset(paths["procedural-train"])
    counts = pool.summary(verify=False)["agents"]
    per_agent = sizes.small * 2 // sizes.procedural
    assert len(counts) == sizes.procedural and set(counts.values()) == {per_agent}
    assert {"standard", "no_left"} <= set(counts) and "left_right" not in counts
    assert sum(counts.values()) <= open_dataset(paths["pooled-train"]).num_episodes
    # a training agent's procedural episodes are the first of its own training set (generation is prefix-stable)
    own = open_dataset(dataset_path(tmp_path, LEVEL, "standard-train"))
    mine = open_dataset(dataset_path(tmp_path, LEVEL, "procedural/standard"))
    assert list(mine.seeds) == list(own.seeds[:per_agent])
