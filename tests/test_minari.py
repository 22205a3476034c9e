"""Minari export and import: the round trip is exact, Minari reads the export on its own, bad input is one
clear error."""

from __future__ import annotations

import json
import subprocess
import sys
from types import SimpleNamespace

import minari
import numpy as np
import pytest
from conftest import error_exit_code
from conftest import run_main as run_cli
from gymnasium import spaces

import ucap.data.minari as ucap_minari
from ucap.core.embodiments import get_embodiment
from ucap.core.errors import UcapError
from ucap.data.examples import generate_examples
from ucap.data.generate import GenerationConfig, generate
from ucap.data.minari import action_space, export_minari, import_minari, observation_space
from ucap.data.store import open_dataset, write_mix


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("minari-data")
    d = SimpleNamespace(root=root)
    d.wsad = generate(GenerationConfig("goto-distractor", "wsad", 12, block_size=6), root / "wsad.zarr", workers=1)
    d.std = generate(GenerationConfig("goto-distractor", "standard", 8, block_size=8), root / "std.zarr", workers=1)
    d.mix = write_mix([d.wsad, d.std], root / "mix.zarr", command="ucap data mix wsad.zarr std.zarr")
    d.examples = generate_examples("goto-distractor", ["wsad", "dir8"], root / "examples.zarr", per_agent=2)
    return d


def assert_same_episodes(original, restored) -> None:
    assert len(restored) == len(original)
    for name in ("lengths", "agents", "seeds", "start_hashes"):
        assert np.array_equal(getattr(restored, name), getattr(original, name)), name
    for i in range(len(original)):
        a, b = original.episode(i), restored.episode(i)
        assert a.keys() == b.keys()
        for key, value in a.items():
            if isinstance(value, np.ndarray):
                assert b[key].dtype == value.dtype and np.array_equal(b[key], value), (i, key)
            else:
                assert b[key] == value, (i, key)


def export_import(path, tmp_path, **kwargs):
    exported = export_minari(path, tmp_path / "minari", **kwargs)
    return exported, open_dataset(import_minari(exported, tmp_path / "back.zarr"))


# --- the round trip ----------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["wsad", "examples"])
def test_round_trip_restores_a_dataset_exactly(name, data, tmp_path):
    original = open_dataset(getattr(data, name))
    _, restored = export_import(original.path, tmp_path)
    assert_same_episodes(original, restored)
    assert restored.summary(verify=True)["checksums"] == "ok"
    # Byte-identical arrays, missions and level: the same content hash as the original.
    assert restored.content_hash == original.content_hash
    kept = {k: v for k, v in original.attrs.items() if k not in ucap_minari._WRITER_ATTRS}
    assert {k: restored.attrs[k] for k in kept} == kept  # config, split, command, level, ...
    assert restored.attrs["imported_from"]["content_hash"] == original.content_hash


@pytest.mark.parametrize("batch_frames", [ucap_minari.BATCH_FRAMES, 7], ids=["one-batch", "small-batches"])
def test_round_trip_of_a_mix_keeps_each_episodes_agent(batch_frames, data, tmp_path, monkeypatch):
    monkeypatch.setattr(ucap_minari, "BATCH_FRAMES", batch_frames)  # batches that cut across sources
    original = open_dataset(data.mix)
    _, restored = export_import(data.mix, tmp_path)
    assert_same_episodes(original, restored)
    assert set(restored.agents.tolist()) == {get_embodiment("wsad").id, get_embodiment("standard").id}
    assert restored.kind == "episodes" and restored.summary(verify=True)["checksums"] == "ok"
    assert restored.attrs["command"] == "ucap data mix wsad.zarr std.zarr"
    assert [s["content_hash"] for s in restored.attrs["mixed_from"]] == \
        [open_dataset(data.wsad).content_hash, open_dataset(data.std).content_hash]


# --- what Minari sees ----------------------------------------------------------------------------

def test_round_trip_of_a_new_agent_defines_it_where_it_is_imported(fresh_registry, tmp_path):
    crab = GenerationConfig("goto", "crab=left_move_no_turn,right_move_no_turn,forward,backward,done", 4)
    exported = export_minari(generate(crab, tmp_path / "crab.zarr", workers=1), tmp_path / "minari")
    fresh_registry()  # another session, which never heard of crab
    restored = open_dataset(import_minari(exported, tmp_path / "back.zarr"))
    assert restored.summary(verify=False)["agents"] == {"crab": 4}
    assert get_embodiment("crab").actions == (16, 17, 2, 18, 6)


def test_minari_loads_the_export(data, tmp_path, monkeypatch):
    original = open_dataset(data.wsad)
    exported = export_minari(data.wsad, tmp_path)
    assert exported == tmp_path / "ucap" / "goto-distractor" / "wsad-v0"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    md = minari.load_dataset("ucap/goto-distractor/wsad-v0")
    assert md.observation_space == observation_space(original.grid) and md.action_space == action_space()
    assert len(md) == len(original) and md.total_steps == int(original.lengths.sum())
    metas = list(md.storage.get_episode_metadata(md.episode_indices))
    for i, (episode, meta) in enumerate(zip(md.iterate_episodes(), metas)):
        ours = original.episode(i)
        assert np.array_equal(episode.observations["image"], ours["frames"])
        assert np.array_equal(episode.observations["direction"], ours["directions"])
        assert episode.observations["mission"] == [ours["mission"]] * len(ours["frames"])
        assert np.array_equal(episode.actions, ours["actions"]) and np.array_equal(episode.rewards, ours["rewards"])
        assert episode.terminations.tolist() == [False] * (len(ours["actions"]) - 1) + [True]
        assert not episode.truncations.any()
        assert (int(meta["seed"]), int(meta["agent"]), meta["agent_name"], int(meta["start_hash"])) == \
            (ours["seed"], ours["agent"], "wsad", ours["start_hash"])
    ucap_meta = md.storage.metadata["ucap"]
    assert (ucap_meta["level"], ucap_meta["split"], ucap_meta["attrs"]["config"]) == \
        ("goto-distractor", "train", original.attrs["config"])


def test_the_recorded_env_replays_an_episode(data, tmp_path, monkeypatch):
    """env_spec is the level's gym id with its entry point: gym.make imports ucap itself, offline."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    export_minari(data.wsad, tmp_path, dataset_id="ucap/replay-v0")
    md = minari.load_dataset("ucap/replay-v0")
    episode, meta = md[0], next(iter(md.storage.get_episode_metadata([0])))
    env = md.recover_environment()
    obs, _ = env.reset(seed=int(meta["seed"]))
    assert np.array_equal(obs["image"], episode.observations["image"][0])
    for action in episode.actions:
        obs, reward, terminated, _, _ = env.step(int(action))
    assert np.array_equal(obs["image"], episode.observations["image"][-1]) and terminated
    assert np.float32(reward) == episode.rewards[-1]


def test_example_trajectories_terminate_only_on_success(data, tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    export_minari(data.examples, tmp_path, dataset_id="ucap/examples-v0")
    md = minari.load_dataset("ucap/examples-v0")
    for episode in md.iterate_episodes():
        assert episode.terminations.tolist() == (episode.rewards > 0).tolist()
    assert md.storage.metadata["algorithm_name"] == "ucap example trajectories"


def test_import_ucap_does_not_import_minari():
    code = "import sys, ucap, ucap.data.minari, ucap.cli; assert 'minari' not in sys.modules"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, check=False).returncode == 0


# --- bad input -----------------------------------------------------------------------------------

def test_export_refuses_to_overwrite(data, tmp_path):
    first = export_minari(data.wsad, tmp_path)
    before = sorted(p.name for p in first.rglob("*"))
    with pytest.raises(UcapError, match="already exists"):
        export_minari(data.wsad, tmp_path)
    assert sorted(p.name for p in first.rglob("*")) == before


@pytest.mark.parametrize("dataset_id", ["ucap/no-version", "ucap/bad id-v0", "-v0"])
def test_export_rejects_a_bad_id(data, tmp_path, dataset_id):
    with pytest.raises(UcapError, match="bad Minari dataset id"):
        export_minari(data.wsad, tmp_path, dataset_id=dataset_id)


def test_export_of_something_else_is_a_clear_error(tmp_path):
    (tmp_path / "notes").mkdir()
    with pytest.raises(UcapError, match="not a readable ucap dataset|not a ucap dataset"):
        export_minari(tmp_path / "notes", tmp_path / "out")
    with pytest.raises(UcapError, match="no dataset at"):
        export_minari(tmp_path / "missing.zarr", tmp_path / "out")


def test_interrupted_export_leaves_no_dataset(data, tmp_path, monkeypatch):
    def fail(*_):
        raise KeyboardInterrupt
    monkeypatch.setattr(ucap_minari, "_ucap_metadata", fail)
    with pytest.raises(KeyboardInterrupt):
        export_minari(data.wsad, tmp_path)
    assert not (tmp_path / "ucap" / "goto-distractor" / "wsad-v0").exists()


def test_import_rejects_missing_or_non_minari_sources(data, tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "root"))
    with pytest.raises(UcapError, match="no Minari dataset"):
        import_minari("ucap/nothing-v0", tmp_path / "a.zarr")
    with pytest.raises(UcapError, match="not a Minari dataset"):
        import_minari(data.wsad, tmp_path / "a.zarr")  # a ucap dataset, not a Minari one
    assert not (tmp_path / "a.zarr").exists()


def test_import_by_id_and_refusing_to_overwrite(data, tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    export_minari(data.wsad, tmp_path, dataset_id="shared/wsad-v0")
    out = import_minari("shared/wsad-v0", tmp_path / "back.zarr")
    assert open_dataset(out).content_hash == open_dataset(data.wsad).content_hash
    with pytest.raises(UcapError, match="already exists"):
        import_minari("shared/wsad-v0", out)


def _foreign(root, actions: int, **spaces_) -> str:
    """A Minari dataset made without ucap: one random episode."""
    rng = np.random.default_rng(0)
    obs_space = spaces.Dict({**observation_space((8, 8)).spaces, **spaces_})
    buffer = minari.data_collector.EpisodeBuffer(
        observations={"image": rng.integers(0, 11, (4, 8, 8, 3), dtype=np.uint8),
                      "direction": np.zeros(4, dtype=np.int64), "mission": ["go to the red ball"] * 4},
        actions=np.zeros(3, dtype=np.int64), rewards=np.zeros(3), terminations=np.zeros(3, bool),
        truncations=np.zeros(3, bool), infos={})
    dataset_id = f"foreign/d{actions}-v0"
    with ucap_minari._datasets_root(root), pytest.warns(UserWarning):
        minari.create_dataset_from_buffers(dataset_id, [buffer], observation_space=obs_space,
                                           action_space=spaces.Discrete(actions))
    return root / dataset_id


def test_foreign_minari_dataset_is_refused(tmp_path):
    same_spaces = _foreign(tmp_path, 19)
    with pytest.raises(UcapError, match="not made by `ucap data export`"):
        import_minari(same_spaces, tmp_path / "a.zarr")
    with pytest.raises(UcapError, match="action space"):
        import_minari(_foreign(tmp_path, 7), tmp_path / "a.zarr")
    assert not (tmp_path / "a.zarr").exists()


def _edit_ucap_metadata(exported, change) -> None:
    path = exported / "data" / "metadata.json"
    metadata = json.loads(path.read_text())
    change(metadata["ucap"])
    path.write_text(json.dumps(metadata))


@pytest.mark.parametrize("change,needle", [
    (lambda m: m.update(format_version=99), "format version 99"),
    (lambda m: m.pop("format"), "not made by `ucap data export`"),
    (lambda m: m["embodiments"][4].update(name="moonwalker"), "is 'moonwalker'"),
    (lambda m: m["embodiments"].pop(4), "agent id 4 is not in"),
    (lambda m: m["attrs"].update(grid=[9, 9]), "images are 8x8"),
], ids=["version", "no-format", "other-agent", "unknown-agent", "grid"])
def test_changed_ucap_metadata_is_a_clear_error(data, tmp_path, change, needle):
    exported = export_minari(data.wsad, tmp_path)
    _edit_ucap_metadata(exported, change)
    with pytest.raises(UcapError, match=needle):
        import_minari(exported, tmp_path / "back.zarr")
    assert not (tmp_path / "back.zarr").exists()


def test_changed_episodes_are_detected(data, tmp_path):
    exported = export_minari(data.wsad, tmp_path)
    md = minari.MinariDataset(exported / "data")
    md.storage.update_episode_metadata([{"start_hash": 12345}], [3])
    with pytest.raises(UcapError, match="episode 3's first frame and mission do not match"):
        import_minari(exported, tmp_path / "back.zarr")
    assert not (tmp_path / "back.zarr").exists() and not (tmp_path / "back.zarr.tmp").exists()


def test_missing_minari_package_is_a_clear_error(data, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "minari", None)  # makes `import minari` fail
    for call in (lambda: export_minari(data.wsad, tmp_path), lambda: import_minari(tmp_path, tmp_path / "a.zarr")):
        with pytest.raises(UcapError, match=r"pip install 'ucap\[minari\]'"):
            call()


# --- the command line ----------------------------------------------------------------------------

def run_main(*args) -> tuple[int, str, str]:
    result = run_cli(args)
    return result.returncode, result.stdout, result.stderr


def test_cli_export_and_import(data, tmp_path):
    code, out, err = run_main("data", "export", "--format", "minari", data.mix, "--out", tmp_path / "m",
                              "--id", "ucap/goto-distractor/pooled-v0")
    assert code == 0, err
    exported = tmp_path / "m" / "ucap" / "goto-distractor" / "pooled-v0"
    assert out.strip() == str(exported)
    code, out, err = run_main("data", "import", "--format", "minari", exported, "--out", tmp_path / "back.zarr")
    assert code == 0, err
    assert out.strip() == str(tmp_path / "back.zarr")
    assert_same_episodes(open_dataset(data.mix), open_dataset(tmp_path / "back.zarr"))


@pytest.mark.parametrize("args,needle", [
    (["export", "--format", "hdf5", "{wsad}", "--out", "{tmp}"], "invalid choice: 'hdf5'"),
    (["export", "{wsad}", "--out", "{tmp}"], "--format"),
    (["export", "--format", "minari", "{tmp}/missing.zarr", "--out", "{tmp}"], "no dataset at"),
    (["import", "--format", "minari", "{wsad}", "--out", "{tmp}/a.zarr"], "not a Minari dataset"),
], ids=["unknown-format", "no-format", "missing-dataset", "import-not-minari"])
def test_cli_bad_input_is_one_error_line(args, needle, data, tmp_path):
    code, out, err = run_main("data", *[a.format(wsad=data.wsad, tmp=tmp_path) for a in args])
    lines = err.strip().splitlines()
    assert out == "" and len(lines) == 1 and lines[0].startswith("ucap: error:") and needle in lines[0], err
    assert code == error_exit_code(lines[0])
