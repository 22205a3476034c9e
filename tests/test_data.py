"""The dataset subsystem: generation, splits, the zarr store, mixes, examples and windows.

Datasets are small (tens to hundreds of episodes) with small blocks, so that
every property is exercised across several blocks; the shared ones are made
once per module. Real-subprocess tests of the command line (kill -9 and
resume, shards, bad input) are in ``test_data_cli.py``.
"""

from __future__ import annotations

import importlib
import json
import shutil
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import zarr

from ucap.core.embodiments import PAPER_AGENTS, PRIMITIVES, get_embodiment, move_offset
from ucap.core.errors import UcapError
from ucap.data.examples import example_episodes, generate_examples, pad_front
from ucap.data.generate import Block, GenerationConfig, block_path, generate, merge, run_blocks
from ucap.data.store import ARRAY_NAMES, FORMAT_VERSION, open_dataset, write_mix
from ucap.data.windows import WindowLoader, _groups
from ucap.world.envs import make_env
from ucap.world.seeds import SPLITS, layout_hash, split_of, split_seeds

# Not `import ucap.data.generate as gen`: the package re-exports the function `generate`,
# which shadows the submodule as an attribute of `ucap.data`.
gen = importlib.import_module("ucap.data.generate")

LEVELS = ("goto", "goto-distractor", "goto-distractor-large")
#: 1 + number of moves and turns of agents 0-7 (paper, REFERENCE.md section 5).
EXAMPLE_FRAMES = (4, 3, 3, 6, 5, 10, 4, 7)

# The configuration most tests share: 10 blocks of 20 episodes.
STD = GenerationConfig("goto-distractor", "standard", 200, block_size=20)


# --- helpers -----------------------------------------------------------------------


def episode_arrays_equal(a: dict, b: dict) -> bool:
    keys = ("frames", "directions", "actions", "rewards")
    same_arrays = all(a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k]) for k in keys)
    same_meta = all(a[k] == b[k] for k in ("mission", "level", "agent", "seed", "start_hash"))
    return same_arrays and same_meta


def assert_same_dataset(a, b, sample=(0, 1, -1)):
    """Equal content hash, equal episode tables, and equal arrays for a few episodes."""
    assert a.content_hash == b.content_hash
    assert a.num_episodes == b.num_episodes and a.missions == b.missions
    for name in ("lengths", "seeds", "start_hashes", "agents", "mission_ids", "frame_start"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    for i in sample:
        i = i % a.num_episodes
        assert episode_arrays_equal(a.episode(i), b.episode(i)), i


def replay(level: str, agent, episode: dict) -> None:
    """Reset the real env with the stored seed, run the stored actions, compare everything."""
    emb = get_embodiment(agent)
    env = make_env(level, emb)
    obs, _ = env.reset(seed=episode["seed"])
    frames, actions = episode["frames"], episode["actions"]
    assert len(frames) == len(actions) + 1 == len(episode["directions"])
    assert len(episode["rewards"]) == len(actions)
    assert frames.dtype == np.uint8 and actions.dtype == np.uint8 and episode["rewards"].dtype == np.float32
    assert np.array_equal(frames[0], obs["image"])
    assert episode["directions"][0] == obs["direction"]
    assert episode["mission"] == obs["mission"]
    assert layout_hash(frames[0], episode["mission"]) == episode["start_hash"]
    assert episode["agent"] == emb.id
    for t, action in enumerate(actions.tolist()):
        assert action in emb.action_set
        obs, reward, terminated, truncated, info = env.step(action)
        assert np.array_equal(frames[t + 1], obs["image"]), t
        assert episode["directions"][t + 1] == obs["direction"]
        assert episode["rewards"][t] == np.float32(reward)
        assert info["legal"] and not truncated
        assert terminated == (t == len(actions) - 1)
    assert info["success"] and episode["rewards"][-1] > 0 and not episode["rewards"][:-1].any()


def make(config: GenerationConfig, path: Path, workers: int = 2):
    return open_dataset(generate(config, path, workers=workers))


# --- shared datasets ----------------------------------------------------------------


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    d = SimpleNamespace(root=root)
    d.std = make(STD, root / "std.zarr", workers=2)
    d.std_w1 = make(STD, root / "std-w1.zarr", workers=1)
    d.std_val = make(replace(STD, episodes=60, split="val"), root / "std-val.zarr")
    d.std_test = make(replace(STD, episodes=60, split="test"), root / "std-test.zarr")
    d.dir8 = make(replace(STD, agent="dir8", episodes=100), root / "dir8.zarr")
    d.dir8_val = make(replace(STD, agent="dir8", episodes=40, split="val"), root / "dir8-val.zarr")
    d.dir8_test = make(replace(STD, agent="dir8", episodes=40, split="test"), root / "dir8-test.zarr")
    d.ml0 = make(replace(STD, min_length=0), root / "ml0.zarr")
    # goto: one object, few distinct layouts, so blocks repeat each other's layouts.
    d.goto_config = GenerationConfig("goto", "standard", 400, block_size=20)
    d.goto_parts = root / "goto-kept-parts"
    run_blocks(d.goto_config, d.goto_parts, list(range(d.goto_config.num_blocks)), workers=2)
    shutil.copytree(d.goto_parts, root / "goto.zarr.parts")  # generate() reuses these blocks
    d.goto = make(d.goto_config, root / "goto.zarr")
    # The maze: 19x19 frames, so a few hundred frames fill a storage chunk (several window groups).
    d.large = make(GenerationConfig("goto-distractor-large", "wsad", 120, block_size=30), root / "large.zarr")
    return d


# --- configuration ------------------------------------------------------------------


@pytest.mark.parametrize("kwargs,needle", [
    ({"episodes": 0}, "--episodes"),
    ({"episodes": -5}, "--episodes"),
    ({"seed": -1}, ">= 0"),
    ({"min_length": -1}, ">= 0"),
    ({"block_size": -1}, ">= 0"),
    ({"split": "holdout"}, "unknown split"),
    ({"agent": "moonwalker"}, "unknown agent"),
    ({"level": "nowhere"}, "unknown level"),
])
def test_config_rejects_bad_values(kwargs, needle):
    base = {"level": "goto", "agent": "standard", "episodes": 10}
    with pytest.raises(UcapError, match=needle):
        GenerationConfig(**{**base, **kwargs})


def test_config_normalises_names_and_defaults():
    c = GenerationConfig("ucap/GoToDistractor-v0", 5, 10)
    assert (c.level, c.agent, c.block_size) == ("goto-distractor", "dir8", 1000)
    assert GenerationConfig("goto-distractor-large", "standard", 10).block_size == 250
    c = GenerationConfig("goto", "standard", 45, block_size=20)
    assert c.num_blocks == 3 and [c.quota(b) for b in range(3)] == [20, 20, 5]
    assert all(c.generated(b) > c.quota(b) for b in range(3))  # spares
    # The fingerprint covers what the blocks depend on, not the dataset size.
    assert c.block_fingerprint() == replace(c, episodes=4000).block_fingerprint()
    for change in ({"seed": 1}, {"min_length": 5}, {"block_size": 21}, {"split": "val"}, {"agent": "wsad"}):
        assert replace(c, **change).block_fingerprint() != c.block_fingerprint()


# --- determinism ---------------------------------------------------------------------


def test_same_dataset_whatever_the_number_of_workers(data):
    assert data.std.num_episodes == 200 and data.std.num_frames == int(data.std.lengths.sum()) + 200
    assert_same_dataset(data.std, data.std_w1, sample=(0, 1, 19, 20, 57, 133, 199))
    assert data.std.verify() == [] and data.std_w1.verify() == []
    # Same bytes in every array, not just the same hash.
    for name in ARRAY_NAMES:
        assert data.std.attrs["checksums"][name] == data.std_w1.attrs["checksums"][name]
        assert np.array_equal(data.std.sources[0].group[name][:], data.std_w1.sources[0].group[name][:]), name


def test_other_seed_gives_other_dataset(tmp_path, data):
    other = make(replace(STD, episodes=40, seed=1), tmp_path / "seed1.zarr")
    assert other.content_hash != data.std.content_hash
    assert not set(other.seeds.tolist()) & set(data.std.seeds.tolist())


def test_smaller_dataset_is_a_prefix(tmp_path, data):
    """Blocks do not depend on the dataset size: 60 episodes are the first 60 of 200."""
    small = make(replace(STD, episodes=60), tmp_path / "small.zarr")
    assert np.array_equal(small.seeds, data.std.seeds[:60])
    assert np.array_equal(small.start_hashes, data.std.start_hashes[:60])
    for i in (0, 30, 59):
        assert episode_arrays_equal(small.episode(i), data.std.episode(i))


# --- splits ----------------------------------------------------------------------------


def test_splits_are_disjoint_within_and_across_agents(data):
    datasets = {("standard", "train"): data.std, ("standard", "val"): data.std_val,
                ("standard", "test"): data.std_test, ("dir8", "train"): data.dir8,
                ("dir8", "val"): data.dir8_val, ("dir8", "test"): data.dir8_test}
    for (agent, split), ds in datasets.items():
        assert ds.attrs["split"] == split and ds.summary(verify=False)["split"] == split
        assert {get_embodiment(int(a)).name for a in ds.agents} == {agent}
        assert {split_of(int(h)) for h in ds.start_hashes} == {split}
    for (a1, s1), d1 in datasets.items():
        for (a2, s2), d2 in datasets.items():
            if s1 == s2:
                continue
            assert not set(d1.start_hashes.tolist()) & set(d2.start_hashes.tolist()), (a1, s1, a2, s2)
            assert not set(d1.seeds.tolist()) & set(d2.seeds.tolist()), (a1, s1, a2, s2)


def test_stored_start_hash_is_the_layout_of_the_seed(data):
    """The split is decided by the layout itself: re-deriving it from the seed agrees."""
    for ds in (data.std_val, data.dir8_test):
        env = make_env(ds.level)
        for i in range(0, ds.num_episodes, 7):
            obs, _ = env.reset(seed=int(ds.seeds[i]))
            assert layout_hash(obs["image"], obs["mission"]) == ds.start_hashes[i]


@pytest.mark.parametrize("level", LEVELS)
def test_split_seeds_never_hash_into_train(level, data):
    test = split_seeds(level, "test", 25)
    val = split_seeds(level, "val", 15)
    assert split_seeds(level, "test", 25) == test  # the shared evaluation stream is fixed
    assert len(set(test)) == 25 and not set(test) & set(val)
    env = make_env(level)
    hashes = {}
    for split, seeds in (("test", test), ("val", val)):
        for seed in seeds:
            obs, _ = env.reset(seed=seed)
            h = layout_hash(obs["image"], obs["mission"])
            assert split_of(h) == split != "train"
            hashes.setdefault(split, set()).add(h)
    assert not hashes["test"] & hashes["val"]
    if level == "goto-distractor":  # and none is in the training sets
        for ds in (data.std, data.dir8):
            assert not hashes["test"] & set(ds.start_hashes.tolist())
            assert not set(test) & set(ds.seeds.tolist())


def test_split_fractions_are_roughly_80_10_10():
    counts = dict.fromkeys(SPLITS, 0)
    for h in np.random.default_rng(0).integers(0, 2**63 - 1, 20_000).tolist():
        counts[split_of(h)] += 1
    assert 0.77 < counts["train"] / 20_000 < 0.83
    assert 0.08 < counts["val"] / 20_000 < 0.12 and 0.08 < counts["test"] / 20_000 < 0.12


# --- duplicates and min-length ------------------------------------------------------


def test_no_layout_repeats_within_a_dataset(data):
    for ds in (data.std, data.std_val, data.std_test, data.dir8, data.dir8_val, data.dir8_test, data.ml0,
               data.goto, data.large):
        assert len(np.unique(ds.start_hashes)) == ds.num_episodes
        assert ds.summary(verify=False)["unique_start_states"] == ds.num_episodes


def test_assembly_drops_layouts_repeated_across_blocks(data):
    """On goto, blocks repeat each other's layouts; the dataset keeps first occurrences only."""
    config, fp = data.goto_config, data.goto_config.block_fingerprint()
    blocks = [Block.load(block_path(data.goto_parts, b), fp, b) for b in range(config.num_blocks)]
    assert all(b is not None for b in blocks)
    expected, seen, repeats = [], set(), 0
    for b, block in enumerate(blocks):
        hashes = block.hashes.tolist()
        assert len(set(hashes)) == len(hashes)  # unique within a block already
        repeats += sum(h in seen for h in hashes[:config.quota(b)])
        keep = [h for h in hashes if h not in seen][:config.quota(b)]
        assert len(keep) == config.quota(b)  # the spares were enough here
        expected += keep
        seen.update(keep)
    assert repeats >= 1, "the test needs layouts that repeat across blocks"
    assert data.goto.start_hashes.tolist() == expected
    assert len(set(expected)) == data.goto.num_episodes == 400


def test_block_extension_when_spares_run_out(tmp_path, monkeypatch, data):
    """With no spares every cross-block repeat forces a block extension; the dataset is unchanged."""
    monkeypatch.setattr(GenerationConfig, "generated", lambda self, block: self.quota(block))
    extended = []
    original = gen.generate_block

    def spy(config, block, count=None, progress=None):
        if count is not None:
            extended.append(block)
        return original(config, block, count=count, progress=progress)

    monkeypatch.setattr(gen, "generate_block", spy)
    ds = make(data.goto_config, tmp_path / "goto-nospares.zarr", workers=2)
    assert extended, "no block was extended"
    assert_same_dataset(ds, data.goto, sample=(0, 150, 399))


def test_min_length_filter(tmp_path, data):
    assert data.std.lengths.min() >= 4 and data.dir8.lengths.min() >= 4 and data.large.lengths.min() >= 4
    assert data.ml0.lengths.min() < 4  # short plans exist and were kept
    assert data.ml0.content_hash != data.std.content_hash
    assert data.ml0.attrs["config"]["min_length"] == 0 and data.std.attrs["config"]["min_length"] == 4
    # Short episodes are complete episodes too.
    short = [i for i in range(data.ml0.num_episodes) if data.ml0.lengths[i] < 4][:3]
    for i in short:
        replay(data.ml0.level, "standard", data.ml0.episode(i))
    # A stricter filter is deterministic as well.
    config = replace(STD, episodes=60, min_length=7)
    a = make(config, tmp_path / "ml7-w1.zarr", workers=1)
    b = make(config, tmp_path / "ml7-w2.zarr", workers=2)
    assert a.lengths.min() >= 7
    assert_same_dataset(a, b, sample=(0, 25, 59))


# --- round trip --------------------------------------------------------------------------


@pytest.mark.parametrize("name,agent", [("std", "standard"), ("std_val", "standard"), ("dir8", "dir8"),
                                        ("dir8_test", "dir8"), ("goto", "standard"), ("large", "wsad")])
def test_every_field_round_trips_through_the_env(name, agent, data):
    ds = getattr(data, name)
    for i in sorted({0, 1, ds.num_episodes // 2, ds.num_episodes - 1, 23}):
        episode = ds.episode(i)
        assert episode["level"] == ds.level
        assert episode["seed"] == ds.seeds[i] and episode["start_hash"] == ds.start_hashes[i]
        assert len(episode["actions"]) == ds.lengths[i]
        replay(ds.level, agent, episode)


def test_maze_episodes_open_doors(data):
    """The large level's plans include toggles; frames record the doors opening."""
    toggles = [i for i in range(data.large.num_episodes) if 5 in data.large.episode(i)["actions"]]
    assert toggles
    replay(data.large.level, "wsad", data.large.episode(toggles[0]))


# --- summary -------------------------------------------------------------------------


def test_summary_reports_the_dataset(data):
    s = data.std.summary()
    lengths = data.std.lengths
    assert s["kind"] == "episodes" and s["level"] == "goto-distractor" and s["grid"] == [8, 8]
    assert s["episodes"] == 200 and s["frames"] == int(lengths.sum()) + 200
    assert s["agents"] == {"standard": 200}
    assert s["mean_length"] == pytest.approx(float(lengths.mean())) and s["max_length"] == int(lengths.max())
    assert s["unique_start_states"] == 200 and s["split"] == "train"
    assert s["seed_range"] == [int(data.std.seeds.min()), int(data.std.seeds.max())]
    assert s["checksums"] == "ok" and s["format_version"] == FORMAT_VERSION
    assert s["content_hash"] == data.std.content_hash and s["sources"] is None
    assert data.std.summary(verify=False)["checksums"] == "not checked"
    assert data.std.attrs["config"] == STD.to_dict()


# --- resume ------------------------------------------------------------------------------


def test_resume_reuses_finished_blocks_and_redoes_the_rest(tmp_path, monkeypatch, data):
    out = tmp_path / "resumed.zarr"
    parts = tmp_path / "resumed.zarr.parts"
    run_blocks(STD, parts, [0, 2, 5, 9], workers=1)
    # Blocks of another configuration in the way are not reused.
    other = replace(STD, seed=3)
    run_blocks(other, tmp_path / "other-parts", [1, 3], workers=1)
    for b in (1, 3):
        shutil.copy(block_path(tmp_path / "other-parts", b), block_path(parts, b))
    # An in-flight block of a killed writer.
    (parts / "block-000004.npz.12345.tmp").write_bytes(b"half a block")
    computed = []
    original = gen.generate_block

    def spy(config, block, count=None, progress=None):
        computed.append(block)
        return original(config, block, count=count, progress=progress)

    monkeypatch.setattr(gen, "generate_block", spy)
    ds = make(STD, out, workers=1)
    assert sorted(computed) == [1, 3, 4, 6, 7, 8]
    assert_same_dataset(ds, data.std, sample=(0, 20, 45, 199))
    assert not parts.exists() and not (tmp_path / "resumed.zarr.tmp").exists()


def test_leftover_tmp_directory_does_not_prevent_completion(tmp_path, data):
    out = tmp_path / "left.zarr"
    junk = tmp_path / "left.zarr.tmp"
    (junk / "frames").mkdir(parents=True)
    (junk / "zarr.json").write_text("{not json")
    with pytest.raises(UcapError, match="unfinished generation"):
        open_dataset(out)
    ds = make(STD, out)
    assert not junk.exists()
    assert_same_dataset(ds, data.std)


def test_leftover_parts_after_assembly_are_removed(tmp_path, data):
    """Killed between writing the dataset and removing OUT.parts: the re-run just cleans up."""
    out = tmp_path / "done.zarr"
    shutil.copytree(data.std.path, out)
    parts = tmp_path / "done.zarr.parts"
    run_blocks(STD, parts, [0], workers=1)
    assert generate(STD, out, workers=1) == out
    assert not parts.exists()
    assert open_dataset(out).content_hash == data.std.content_hash


def test_generate_refuses_to_overwrite_another_dataset(tmp_path, data):
    out = tmp_path / "taken.zarr"
    shutil.copytree(data.std.path, out)
    with pytest.raises(UcapError, match="different settings"):
        generate(replace(STD, seed=5), out, workers=1)
    assert open_dataset(out).content_hash == data.std.content_hash
    assert not (tmp_path / "taken.zarr.parts").exists()


def test_damaged_block_file_is_recomputed(tmp_path, data):
    out = tmp_path / "damaged.zarr"
    parts = tmp_path / "damaged.zarr.parts"
    run_blocks(STD, parts, [0, 1], workers=1)
    f = block_path(parts, 1)
    f.write_bytes(f.read_bytes()[:1000])  # e.g. an interrupted copy of the parts
    assert open_dataset(generate(STD, out, workers=2)).content_hash == data.std.content_hash


# --- shards -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    root = tmp_path_factory.mktemp("shards")
    dirs = [generate(STD, root / f"shard{i}", workers=2, shard=f"{i}/3") for i in range(3)]
    return root, dirs


def test_shards_merge_into_the_single_machine_dataset(tmp_path, shards, data):
    root, dirs = shards
    for i, d in enumerate(dirs):
        manifest = json.loads((d / "shard.json").read_text())
        assert manifest["shard"] == [i, 3] and manifest["config"] == STD.to_dict()
        assert manifest["blocks"] == [b for b in range(10) if b % 3 == i]
        assert sorted(p.name for p in d.glob("block-*.npz")) == [f"block-{b:06d}.npz" for b in manifest["blocks"]]
    merged = open_dataset(merge(dirs, tmp_path / "merged.zarr"))
    assert_same_dataset(merged, data.std, sample=(0, 21, 77, 199))
    assert merged.verify() == []
    again = open_dataset(merge(dirs[::-1], tmp_path / "merged-reversed.zarr"))
    assert again.content_hash == data.std.content_hash
    assert all((d / "shard.json").exists() for d in dirs)  # merging leaves the shards alone


def test_merge_rejects_incomplete_or_mismatched_shards(tmp_path, shards):
    root, dirs = shards
    with pytest.raises(UcapError, match="complete set"):
        merge(dirs[:2], tmp_path / "a.zarr")
    with pytest.raises(UcapError, match="complete set"):
        merge([dirs[0], dirs[0], dirs[2]], tmp_path / "b.zarr")
    foreign = generate(replace(STD, seed=9), tmp_path / "foreign1", workers=1, shard="1/3")
    with pytest.raises(UcapError, match="different settings"):
        merge([dirs[0], foreign, dirs[2]], tmp_path / "c.zarr")
    half = generate(replace(STD, episodes=60), tmp_path / "half", workers=1, shard="0/2")
    with pytest.raises(UcapError, match="different settings"):
        merge([*dirs, half], tmp_path / "d.zarr")
    unfinished = tmp_path / "unfinished"
    shutil.copytree(dirs[1], unfinished)
    (unfinished / "shard.json").unlink()
    with pytest.raises(UcapError, match="not a finished shard"):
        merge([dirs[0], unfinished, dirs[2]], tmp_path / "e.zarr")
    emptied = tmp_path / "emptied"
    shutil.copytree(dirs[1], emptied)
    for f in emptied.glob("block-*.npz"):
        f.unlink()
    with pytest.raises(UcapError, match="missing"):
        merge([dirs[0], emptied, dirs[2]], tmp_path / "f.zarr")
    existing = tmp_path / "exists.zarr"
    existing.mkdir()
    with pytest.raises(UcapError, match="already exists"):
        merge(dirs, existing)
    for name in "abcdef":
        assert not (tmp_path / f"{name}.zarr").exists() and not (tmp_path / f"{name}.zarr.tmp").exists()


def test_merge_with_a_damaged_shard_block_is_a_clear_error(tmp_path, shards):
    root, dirs = shards
    damaged = tmp_path / "damaged"
    shutil.copytree(dirs[1], damaged)
    f = block_path(damaged, 1)
    f.write_bytes(f.read_bytes()[:500])
    with pytest.raises(UcapError, match="block 1 of 10 is missing"):
        merge([dirs[0], damaged, dirs[2]], tmp_path / "m.zarr")


# --- corruption --------------------------------------------------------------------------


def chunk_files(path: Path, array: str) -> list[Path]:
    return sorted(p for p in (path / array / "c").rglob("*") if p.is_file())


def edit_attrs(path: Path, **changes):
    meta = json.loads((path / "zarr.json").read_text())
    meta["attributes"].update(changes)
    (path / "zarr.json").write_text(json.dumps(meta))


@pytest.fixture
def copy_of_std(tmp_path, data):
    out = tmp_path / "copy.zarr"
    shutil.copytree(data.std.path, out)
    return out


def test_flipped_bytes_in_frames_fail_the_checksum(copy_of_std):
    chunk = chunk_files(copy_of_std, "frames")[0]
    raw = bytearray(chunk.read_bytes())
    for pos in (len(raw) // 2, len(raw) // 2 + 1, len(raw) - 8):
        raw[pos] ^= 0xFF
    chunk.write_bytes(bytes(raw))
    ds = open_dataset(copy_of_std)  # cheap checks pass: every chunk is there
    problems = ds.verify()
    assert len(problems) == 1 and "checksum mismatch in frames" in problems[0]
    assert ds.summary()["checksums"] == problems


def test_missing_chunk_file_is_detected_on_open(copy_of_std):
    chunk_files(copy_of_std, "frames")[0].unlink()
    with pytest.raises(UcapError, match="'frames' has 0 of 1 chunk files"):
        open_dataset(copy_of_std)


def test_missing_array_is_detected_on_open(copy_of_std):
    shutil.rmtree(copy_of_std / "episode_seed")
    with pytest.raises(UcapError, match="truncated"):
        open_dataset(copy_of_std)


@pytest.mark.parametrize("changes,needle", [
    ({"format_version": FORMAT_VERSION + 1}, "format version"),
    ({"format_version": None}, "format version"),
    ({"complete": False}, "incomplete"),
    ({"format": "something-else"}, "not a ucap dataset"),
])
def test_bad_metadata_is_a_clear_error(copy_of_std, changes, needle):
    edit_attrs(copy_of_std, **changes)
    with pytest.raises(UcapError, match=needle):
        open_dataset(copy_of_std)


def test_unreadable_metadata_is_a_clear_error(copy_of_std):
    (copy_of_std / "zarr.json").write_text("{ this is not json")
    with pytest.raises(UcapError, match="not a readable ucap dataset"):
        open_dataset(copy_of_std)


def test_missing_path_mentions_an_unfinished_generation(tmp_path):
    with pytest.raises(UcapError, match="no dataset at") as plain:
        open_dataset(tmp_path / "nothing.zarr")
    assert "unfinished" not in str(plain.value)
    run_blocks(replace(STD, episodes=20), tmp_path / "half.zarr.parts", [0], workers=1)
    with pytest.raises(UcapError, match=r"unfinished generation is at .*half\.zarr\.parts"):
        open_dataset(tmp_path / "half.zarr")


def test_corrupted_episode_table_is_a_clear_error(copy_of_std):
    chunk = chunk_files(copy_of_std, "episode_length")[0]
    raw = bytearray(chunk.read_bytes())
    raw[20] ^= 0xFF  # inside the compressed stream: blosc cannot decode it
    chunk.write_bytes(bytes(raw))
    with pytest.raises(UcapError, match="is corrupted: array 'episode_length' cannot be read"):
        open_dataset(copy_of_std)


# --- mixes ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def mix(data):
    return open_dataset(write_mix([data.std.path, data.dir8.path], data.root / "pooled.zarr", command="test"))


def test_mix_pools_episodes_without_copying_frames(mix, data):
    assert mix.kind == "mix" and mix.level == "goto-distractor"
    assert mix.num_episodes == data.std.num_episodes + data.dir8.num_episodes == 300
    assert mix.num_frames == data.std.num_frames + data.dir8.num_frames
    ids = (get_embodiment("standard").id, get_embodiment("dir8").id)
    assert mix.agents.tolist() == [ids[0]] * 200 + [ids[1]] * 100
    assert mix.summary()["agents"] == {"standard": 200, "dir8": 100}
    assert mix.summary()["checksums"] == "ok" and mix.verify() == []
    assert mix.summary()["sources"] == [str(data.std.path.resolve()), str(data.dir8.path.resolve())]
    assert sorted(mix.missions) == sorted(set(data.std.missions) | set(data.dir8.missions))
    for i in (0, 7, 199):
        assert episode_arrays_equal(mix.episode(i), data.std.episode(i))
    for i in (0, 50, 99):
        assert episode_arrays_equal(mix.episode(200 + i), data.dir8.episode(i))
    # No frames in the mix: only a small table of agents.
    group = zarr.open_group(str(mix.path), mode="r")
    assert "frames" not in group and not (mix.path / "frames").exists()
    assert set(group.array_keys()) == {"episode_agent"}
    size = sum(p.stat().st_size for p in mix.path.rglob("*") if p.is_file())
    assert size < sum(p.stat().st_size for p in (data.std.path / "frames").rglob("*") if p.is_file())


def test_mix_survives_being_moved_with_its_sources(tmp_path, data):
    root = tmp_path / "a"
    root.mkdir()
    for name in ("std.zarr", "dir8.zarr"):
        shutil.copytree(data.root / name, root / name)
    write_mix([root / "std.zarr", root / "dir8.zarr"], root / "mix.zarr")
    moved = tmp_path / "b"
    root.rename(moved)
    ds = open_dataset(moved / "mix.zarr")  # sources are stored as relative paths
    assert ds.num_episodes == 300 and episode_arrays_equal(ds.episode(250), data.dir8.episode(50))


def test_mix_rejects_bad_sources(tmp_path, data, mix):
    with pytest.raises(UcapError, match="different levels"):
        write_mix([data.std.path, data.goto.path], tmp_path / "levels.zarr")
    with pytest.raises(UcapError, match="listed twice"):
        write_mix([data.std.path, data.std.path], tmp_path / "twice.zarr")
    with pytest.raises(UcapError, match="listed twice"):
        write_mix([data.std.path, data.root / ".." / data.root.name / "std.zarr"], tmp_path / "twice2.zarr")
    with pytest.raises(UcapError, match="listed twice"):  # a mix and one of its own sources
        write_mix([mix.path, data.dir8.path], tmp_path / "twice3.zarr")
    with pytest.raises(UcapError, match="no dataset at"):
        write_mix([data.std.path, tmp_path / "missing.zarr"], tmp_path / "missing-src.zarr")
    with pytest.raises(UcapError, match="at least one dataset"):
        write_mix([], tmp_path / "empty.zarr")
    for name in ("levels", "twice", "twice2", "twice3", "missing-src", "empty"):
        assert not (tmp_path / f"{name}.zarr").exists()


def test_mix_of_a_mix_flattens_its_sources(tmp_path, data, mix):
    nested = open_dataset(write_mix([mix.path, data.std_val.path], tmp_path / "nested.zarr"))
    assert [s.path for s in nested.sources] == [d.path.resolve() for d in (data.std, data.dir8, data.std_val)]
    assert nested.num_episodes == 360 and nested.attrs["split"] == "mixed"
    assert episode_arrays_equal(nested.episode(300), data.std_val.episode(0))


def test_mix_detects_a_changed_or_missing_source(tmp_path, data):
    a, b = tmp_path / "a.zarr", tmp_path / "b.zarr"
    shutil.copytree(data.std.path, a)
    shutil.copytree(data.dir8.path, b)
    out = write_mix([a, b], tmp_path / "m.zarr")
    assert open_dataset(out).num_episodes == 300
    shutil.rmtree(b)  # regenerate one source at the same path with another seed
    generate(replace(STD, agent="dir8", episodes=20, seed=1), b, workers=1)
    with pytest.raises(UcapError, match="changed since the mix was made"):
        open_dataset(out)
    shutil.rmtree(b)
    with pytest.raises(UcapError, match="no dataset at"):
        open_dataset(out)


def test_mix_refuses_to_overwrite_a_source(tmp_path, data):
    a, b = tmp_path / "a.zarr", tmp_path / "b.zarr"
    shutil.copytree(data.std.path, a)
    shutil.copytree(data.dir8.path, b)
    with pytest.raises(UcapError, match="would overwrite one of the datasets being mixed"):
        write_mix([a, b], a)
    assert open_dataset(a).content_hash == data.std.content_hash


# --- examples ----------------------------------------------------------------------------------


@pytest.mark.parametrize("level", LEVELS)
def test_examples_show_every_move_once(level, paper_agent):
    emb = get_embodiment(paper_agent)
    examples = example_episodes(level, paper_agent, 2)
    assert len(examples) == 2
    assert examples[0]["start_hash"] != examples[1]["start_hash"]  # distinct layouts
    env = make_env(level, emb)
    for ex in examples:
        assert len(ex["frames"]) == EXAMPLE_FRAMES[paper_agent] == 1 + len(emb.navigation_actions)
        assert ex["actions"].tolist() == list(emb.navigation_actions)  # each once, in the agent's order
        assert ex["agent"] == emb.id and len(ex["directions"]) == len(ex["frames"])
        assert len(ex["rewards"]) == len(ex["actions"])
        assert layout_hash(ex["frames"][0], ex["mission"]) == ex["start_hash"]
        assert split_of(ex["start_hash"]) == "train"
        obs, _ = env.reset(seed=ex["seed"])
        assert np.array_equal(obs["image"], ex["frames"][0]) and obs["mission"] == ex["mission"]
        for t, action in enumerate(ex["actions"].tolist()):
            prim = PRIMITIVES[action]
            dx, dy, new_dir = move_offset(prim, env.agent_dir)
            before = (int(env.agent_pos[0]), int(env.agent_pos[1]), env.agent_dir)
            obs, reward, terminated, truncated, _ = env.step(action)
            after = (int(env.agent_pos[0]), int(env.agent_pos[1]), env.agent_dir)
            assert after == (before[0] + dx, before[1] + dy, new_dir)  # the move had its full effect
            if prim.move is not None:
                assert after[:2] != before[:2]
            if prim.turn or prim.face is not None:
                assert after[2] == new_dir
            if prim.move is None:
                assert after[2] != before[2]  # a pure turn always turns
            assert np.array_equal(obs["image"], ex["frames"][t + 1])
            assert obs["image"][after[0], after[1]].tolist() == [10, 0, after[2]]
            assert ex["directions"][t + 1] == obs["direction"] and ex["rewards"][t] == np.float32(reward)
            assert not truncated


@pytest.mark.parametrize("level", LEVELS)
def test_examples_are_reproducible(level):
    for agent in (0, 5, 7):
        first, second = example_episodes(level, agent, 2), example_episodes(level, agent, 2)
        for a, b in zip(first, second):
            assert a["seed"] == b["seed"]
            assert all(np.array_equal(a[k], b[k]) for k in ("frames", "directions", "actions", "rewards"))
    other_seed = example_episodes(level, 0, 2, seed=1)
    assert {e["seed"] for e in other_seed} != {e["seed"] for e in example_episodes(level, 0, 2)}


def test_example_dataset_round_trips(tmp_path):
    out = generate_examples("goto-distractor", PAPER_AGENTS, tmp_path / "examples.zarr", per_agent=2)
    ds = open_dataset(out)
    assert ds.num_episodes == 16 and ds.attrs["split"] == "examples" and ds.verify() == []
    assert ds.lengths.tolist() == [n - 1 for n in EXAMPLE_FRAMES for _ in range(2)]
    assert ds.agents.tolist() == [a for a in PAPER_AGENTS for _ in range(2)]
    direct = [e for a in PAPER_AGENTS for e in example_episodes("goto-distractor", a, 2)]
    for i, ex in enumerate(direct):
        stored = ds.episode(i)
        assert all(np.array_equal(stored[k], ex[k]) for k in ("frames", "directions", "actions", "rewards"))
        assert (stored["seed"], stored["start_hash"], stored["mission"]) == (ex["seed"], ex["start_hash"],
                                                                            ex["mission"])
    with pytest.raises(UcapError, match="--per-agent"):
        generate_examples("goto", [0], tmp_path / "none.zarr", per_agent=0)
    assert not (tmp_path / "none.zarr").exists()


def test_pad_front():
    for agent in PAPER_AGENTS:
        frames = example_episodes("goto", agent, 1)[0]["frames"]
        padded = pad_front(frames)
        n = len(frames)
        assert padded.shape == (10, *frames.shape[1:]) and padded.dtype == frames.dtype
        assert not padded[:10 - n].any()
        assert np.array_equal(padded[10 - n:], frames)
    frames = example_episodes("goto", 5, 1)[0]["frames"]
    assert np.array_equal(pad_front(frames), frames)  # dir8: already 10 frames
    with pytest.raises(UcapError, match="does not fit"):
        pad_front(frames, 9)


# --- windows ----------------------------------------------------------------------------------


def check_window_batch(ds, batch, window=4):
    b = len(batch["episode"])
    assert batch["frames"].shape == (b, window, *ds.grid, 3) and batch["frames"].dtype == np.uint8
    assert batch["directions"].shape == (b, window) and batch["actions"].shape == (b, window - 1)
    for k in range(b):
        e, t = int(batch["episode"][k]), int(batch["start"][k])
        ep = ds.episode(e)
        length = len(ep["actions"])
        assert 0 <= t < length
        steps = [min(t + j, length) for j in range(window)]
        assert np.array_equal(batch["frames"][k], ep["frames"][steps])
        assert np.array_equal(batch["directions"][k], ep["directions"][steps])
        expected = [int(ep["actions"][t + j]) if t + j < length else -1 for j in range(window - 1)]
        assert batch["actions"][k].tolist() == expected
        assert batch["agent"][k] == ep["agent"] and ds.missions[batch["mission"][k]] == ep["mission"]


def epoch(loader):
    batches = list(loader)
    return batches, np.concatenate([b["episode"] for b in batches])


def test_windows_match_the_episodes(data):
    ds = data.large
    loader = WindowLoader(ds, batch_size=16, seed=3, drop_last=False)
    batches, episodes = epoch(loader)
    assert len(batches) == len(loader) == -(-ds.num_episodes // 16)
    assert sorted(episodes.tolist()) == list(range(ds.num_episodes))  # one window per episode
    for batch in batches:
        check_window_batch(ds, batch)
    # Windows past the end of an episode repeat its last frame and pad actions with -1.
    padded = np.concatenate([(b["actions"] == -1).any(axis=1) for b in batches])
    assert padded.any()


def test_windows_one_per_episode_per_epoch(data):
    ds = data.std
    loader = WindowLoader(ds, batch_size=32, seed=0)
    assert len(loader) == 200 // 32
    first, eps1 = epoch(loader)
    second, eps2 = epoch(loader)
    for eps in (eps1, eps2):
        assert len(eps) == len(loader) * 32 and len(set(eps.tolist())) == len(eps)
    assert all(len(b["episode"]) == 32 for b in first + second)
    assert eps1.tolist() != eps2.tolist()  # a new shuffle each epoch
    for batch in first[:2]:
        check_window_batch(ds, batch)
    # The same seed gives the same epochs.
    again, eps3 = epoch(WindowLoader(ds, batch_size=32, seed=0))
    assert eps3.tolist() == eps1.tolist()
    assert all(np.array_equal(a["frames"], b["frames"]) and np.array_equal(a["start"], b["start"])
               for a, b in zip(first, again))


def test_window_reads_are_bounded(data, monkeypatch):
    ds = data.large
    chunk = ds.sources[0].group["frames"].chunks[0]
    groups = _groups(ds, np.arange(ds.num_episodes))
    assert len(groups) >= 3  # the dataset spans several chunks
    covered = np.concatenate([g.episodes for g in groups])
    assert sorted(covered.tolist()) == list(range(ds.num_episodes))
    for g in groups:
        starts = ds.frame_start[g.episodes]
        assert len(set((starts // chunk).tolist())) == 1  # episodes of a group start in one chunk
        assert g.frame_hi - g.frame_lo <= chunk + int(ds.lengths.max()) + 1
        assert g.frame_lo == starts.min() and g.frame_hi == (starts + ds.lengths[g.episodes] + 1).max()
    loader = WindowLoader(ds, batch_size=8, buffer_groups=2, seed=1)
    reads = []
    original = WindowLoader._windows_of_group

    def spy(self, group):
        reads.append(group.frame_lo)
        return original(self, group)

    monkeypatch.setattr(WindowLoader, "_windows_of_group", spy)
    iterator = iter(loader)
    first = next(iterator)
    assert len(reads) <= 2  # the first batch comes after at most buffer_groups group reads
    rest = list(iterator)
    assert sorted(reads) == sorted(g.frame_lo for g in groups)  # each group read once per epoch
    check_window_batch(ds, first)
    assert len(rest) + 1 == len(loader)


def test_windows_on_a_subset_of_episodes(data):
    ds = data.large
    subset = np.arange(1, ds.num_episodes, 3)
    loader = WindowLoader(ds, batch_size=10, episodes=subset, seed=2, drop_last=False)
    batches, episodes = epoch(loader)
    assert sorted(episodes.tolist()) == subset.tolist()
    for batch in batches:
        check_window_batch(ds, batch)


def test_windows_on_a_mix(mix):
    loader = WindowLoader(mix, batch_size=50, seed=4, drop_last=False)
    batches, episodes = epoch(loader)
    assert sorted(episodes.tolist()) == list(range(mix.num_episodes))
    agents = np.concatenate([b["agent"] for b in batches])
    assert set(agents.tolist()) == {get_embodiment("standard").id, get_embodiment("dir8").id}
    assert np.array_equal(agents, mix.agents[episodes])
    for batch in batches[:3]:
        check_window_batch(mix, batch)
    subset = np.arange(190, 230)  # across the two sources
    _, sub_eps = epoch(WindowLoader(mix, batch_size=7, episodes=subset, drop_last=False))
    assert sorted(sub_eps.tolist()) == subset.tolist()
