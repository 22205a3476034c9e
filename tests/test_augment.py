"""Task-preserving relabelling, replay batches and the grounding stage of the IL policies."""

import numpy as np
import pytest
import torch
from minigrid.core.constants import COLOR_TO_IDX, IDX_TO_COLOR, IDX_TO_OBJECT

from ucap.core.embodiments import DIR_VECTORS, get_embodiment
from ucap.core.errors import UcapError
from ucap.core.grid import AGENT, BALL, BOX, DOOR, KEY
from ucap.data import GenerationConfig, generate, open_dataset, write_mix
from ucap.data.augment import TaskPermutation
from ucap.data.windows import FocusLoader, WindowLoader
from ucap.models.grounding import CellGrounding


@pytest.fixture(scope="module")
def episodes(tmp_path_factory):
    root = tmp_path_factory.mktemp("aug")
    a = generate(GenerationConfig("goto-distractor", "standard", 60, block_size=60), root / "a.zarr", workers=1)
    b = generate(GenerationConfig("goto-distractor", "wsad", 60, block_size=60), root / "b.zarr", workers=1)
    return write_mix([a, b], root / "mix.zarr")


def _matches(frame, direction, mission):
    """Whether the cell the agent faces holds the object the instruction names."""
    x, y = np.argwhere(frame[..., 0] == AGENT)[0]
    dx, dy = DIR_VECTORS[direction % 4]
    kind, color = frame[x + dx, y + dy, :2]
    return mission.endswith(f"{IDX_TO_COLOR[int(color)]} {IDX_TO_OBJECT[int(kind)]}")


@pytest.mark.parametrize("kind", ["colors", "colors+types"])
def test_relabelled_episodes_stay_correct_expert_episodes(episodes, kind):
    ds = open_dataset(episodes)
    relabel = TaskPermutation(kind, list(ds.missions))
    batch = next(iter(WindowLoader(ds, batch_size=256, window=2, every_start=True, seed=0)))
    last = np.flatnonzero(batch["start"] == ds.lengths[batch["episode"]] - 1)  # whose frame 1 is an episode's last
    assert len(last) > 3
    frames, words = relabel(batch["frames"], batch["mission"], np.random.default_rng(1))
    changed = 0
    for i in range(len(frames)):
        before, after = batch["frames"][i], frames[i]
        objects = np.isin(before[..., 0], (KEY, BALL, BOX, DOOR))
        assert np.array_equal(before[~objects], after[~objects])  # walls, floor and the agent untouched
        assert np.array_equal(before[..., 2], after[..., 2])      # states too
        assert (before[..., 0] == DOOR).sum() == (after[..., 0] == DOOR).sum()
        if kind == "colors":
            assert np.array_equal(before[..., 0], after[..., 0])
        changed += words[i] != ds.missions[batch["mission"][i]]
        if i in last:  # the expert's last frame faces the instruction's object, relabelled as the words are
            assert _matches(before[1], batch["directions"][i, 1], ds.missions[batch["mission"][i]])
            assert _matches(after[1], batch["directions"][i, 1], words[i])
    assert changed > len(frames) // 2
    assert set(words) <= set(relabel.vocabulary())
    articles = [ds.missions[m].split()[2] for m in batch["mission"]]
    assert [w.split()[2] for w in words] == articles  # a unique object stays unique ("the"), a shared one "a"


def test_relabelling_is_a_bijection_per_sample(episodes):
    ds = open_dataset(episodes)
    batch = next(iter(WindowLoader(ds, batch_size=32, window=2, seed=0)))
    frames, _ = TaskPermutation("colors", list(ds.missions))(batch["frames"], batch["mission"],
                                                              np.random.default_rng(0))
    for before, after in zip(batch["frames"], frames):
        objects = np.isin(before[..., 0], (KEY, BALL, BOX))
        pairs = set(zip(before[objects][:, 1].tolist(), after[objects][:, 1].tolist()))
        assert len({a for a, _ in pairs}) == len(pairs) == len({b for _, b in pairs})  # one colour -> one colour


def test_relabelling_refuses_instructions_it_cannot_rewrite():
    with pytest.raises(UcapError, match="relabels GoTo instructions"):
        TaskPermutation("colors", ["pick up the red ball"])
    with pytest.raises(UcapError, match="unknown augmentation"):
        TaskPermutation("mirror", ["go to the red ball"])
    assert TaskPermutation("none", ["pick up the red ball"]).vocabulary() == []


def test_focus_batches_hold_the_focus_agents_share_and_replay_the_rest(episodes):
    ds = open_dataset(episodes)
    wsad = get_embodiment("wsad").id
    focus = np.flatnonzero(ds.agents == wsad)
    others = np.flatnonzero(ds.agents != wsad)
    loader = FocusLoader(ds, 20, focus, others, 0.25, seed=[0, 0], window=2, every_start=True)
    batches = list(loader)
    assert len(batches) == len(loader) == int(ds.lengths[focus].sum()) // 5
    for batch in batches:
        assert len(batch["agent"]) == 20 and (batch["agent"] == wsad).sum() == 5
    seen = np.concatenate([b["episode"][b["agent"] == wsad] for b in batches])
    assert set(seen.tolist()) <= set(focus.tolist())
    again = list(FocusLoader(ds, 20, focus, others, 0.25, seed=[0, 0], window=2, every_start=True))
    assert all(np.array_equal(a["frames"], b["frames"]) for a, b in zip(batches, again))  # resumable order


def test_cell_grounding_scores_each_type_and_colour_pair_on_its_own():
    grounding = CellGrounding(text_dim=4)
    grid = np.zeros((1, 3, 3, 3), np.uint8)
    grid[0, 1, 2] = (BALL, COLOR_TO_IDX["red"], 0)
    grid[0, 0, 0] = (BALL, COLOR_TO_IDX["red"], 1)  # the state does not matter
    grid[0, 2, 2] = (KEY, COLOR_TO_IDX["red"], 0)
    logits = grounding(torch.from_numpy(grid), torch.ones(1, 4))
    assert logits.shape == (1, 3, 3)
    assert logits[0, 1, 2] == logits[0, 0, 0] != logits[0, 2, 2]
