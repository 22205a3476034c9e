"""`ucap data ...` as a user runs it: real sub-processes, kill -9 and resume, shards, one-line errors.

Independent commands run concurrently to keep the module quick on 2 cores.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import error_exit_code, run_main

from ucap.core.embodiments import get_embodiment
from ucap.core.errors import UcapError
from ucap.data.generate import GenerationConfig, generate, run_blocks
from ucap.data.store import FORMAT_VERSION, open_dataset

# The CLI's datasets: 6 blocks of 20 episodes.
BASE = GenerationConfig("goto-distractor", "standard", 120, block_size=20)


def config_args(config: GenerationConfig) -> list[str]:
    return ["data", "generate", "--level", config.level, "--agent", config.agent, "--episodes",
            str(config.episodes), "--split", config.split, "--seed", str(config.seed), "--min-length",
            str(config.min_length), "--block-size", str(config.block_size), "--quiet"]


def ucap(*args, prefix=()):
    return subprocess.run([sys.executable, *prefix, *map(str, args)], capture_output=True, text=True,
                          timeout=300)


def ucap_cli(*args):
    return ucap("-m", "ucap.cli", *args)


def ucap_many(commands: list[list]) -> list[subprocess.CompletedProcess]:
    with ThreadPoolExecutor(max_workers=4) as pool:
        return list(pool.map(lambda args: ucap_cli(*args), commands))


def assert_one_error_line(result, needle: str = "") -> str:
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("ucap: error:") and needle in lines[0], lines[0]
    assert result.returncode == error_exit_code(lines[0]), (result.returncode, result.stderr)
    return lines[0]


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli")
    d = SimpleNamespace(root=root)
    d.a = generate(BASE, root / "a.zarr", workers=2)
    d.b = generate(replace(BASE, agent="wsad", episodes=40), root / "b.zarr", workers=2)
    d.goto = generate(GenerationConfig("goto", "standard", 20, block_size=20), root / "goto.zarr", workers=1)
    return d


# --- bad input -------------------------------------------------------------------------------

GENERATE = ["data", "generate", "--level", "goto", "--out", "{out}"]
BAD_INPUT = {
    "unknown-agent": (GENERATE + ["--agent", "moonwalker", "--episodes", "5"], "unknown agent"),
    "unknown-level": (["data", "generate", "--level", "nowhere", "--agent", "standard", "--episodes", "5",
                       "--out", "{out}"], "unknown level"),
    "unknown-level-preset": (["data", "generate", "--level", "nowhere", "--preset", "demo", "--out", "{out}"],
                             "unknown level"),
    "negative-episodes": (GENERATE + ["--agent", "standard", "--episodes", "-3"], "--episodes"),
    "zero-episodes": (GENERATE + ["--agent", "standard", "--episodes", "0"], "--episodes"),
    "text-episodes": (GENERATE + ["--agent", "standard", "--episodes", "many"], "--episodes"),
    "shard-out-of-range": (GENERATE + ["--agent", "standard", "--episodes", "5", "--shard", "3/3"], "--shard"),
    "shard-not-i-of-n": (GENERATE + ["--agent", "standard", "--episodes", "5", "--shard", "half"], "--shard"),
    "shard-of-zero": (GENERATE + ["--agent", "standard", "--episodes", "5", "--shard", "0/0"], "--shard"),
    "shard-three-numbers": (GENERATE + ["--agent", "standard", "--episodes", "5", "--shard", "1/2/3"],
                            "--shard"),
    "preset-with-agent": (GENERATE + ["--preset", "demo", "--agent", "standard"], "--preset"),
    "preset-with-episodes": (GENERATE + ["--preset", "demo", "--episodes", "5"], "--preset"),
    "preset-with-shard": (GENERATE + ["--preset", "demo", "--shard", "0/2"], "--preset"),
    "unknown-preset": (GENERATE + ["--preset", "huge"], "--preset"),
    "no-agent": (GENERATE + ["--episodes", "5"], "--agent"),
    "bad-split": (GENERATE + ["--agent", "standard", "--episodes", "5", "--split", "holdout"], "--split"),
    "negative-min-length": (GENERATE + ["--agent", "standard", "--episodes", "5", "--min-length", "-1"],
                            "--min-length"),
    "zero-workers": (GENERATE + ["--agent", "standard", "--episodes", "5", "--workers", "0"], "--workers"),
    "examples-unknown-agent": (["data", "examples", "--level", "goto", "--agent", "moonwalker", "--out",
                                "{out}"], "unknown agent"),
    "examples-zero-per-agent": (["data", "examples", "--level", "goto", "--per-agent", "0", "--out", "{out}"],
                                "--per-agent"),
    "mix-missing-source": (["data", "mix", "{a}", "{missing}", "--out", "{out}"], "no dataset at"),
    "mix-same-twice": (["data", "mix", "{a}", "{a}", "--out", "{out}"], "listed twice"),
    "mix-two-levels": (["data", "mix", "{a}", "{goto}", "--out", "{out}"], "different levels"),
    "merge-not-a-shard": (["data", "merge", "{a}", "--out", "{out}"], "not a finished shard"),
    "info-missing": (["data", "info", "{missing}"], "no dataset at"),
    "generate-over-other-dataset": (["data", "generate", "--level", "goto-distractor", "--agent", "wsad",
                                     "--episodes", "5", "--out", "{a}"], "already exists"),
}
#: Errors raised after the progress bar has started: the bar's line precedes the error line.
AFTER_PROGRESS_BAR = ("unknown-level-preset", "shard-out-of-range", "shard-not-i-of-n", "shard-of-zero",
                      "shard-three-numbers", "generate-over-other-dataset")
for _name in AFTER_PROGRESS_BAR:  # the same mistakes with --quiet: one line already
    BAD_INPUT[f"{_name}-quiet"] = (BAD_INPUT[_name][0] + ["--quiet"], BAD_INPUT[_name][1])
#: Also run as real processes (the rest run through `ucap.cli.main` in this process).
IN_SUBPROCESS = ("unknown-agent", "unknown-level", "negative-episodes", "shard-out-of-range",
                 "shard-not-i-of-n-quiet", "preset-with-agent", "mix-same-twice", "info-missing",
                 "generate-over-other-dataset-quiet")


@pytest.fixture(scope="module")
def bad_input_results(base, tmp_path_factory):
    root = tmp_path_factory.mktemp("bad-input")
    commands, outs = {}, {}
    for name, (args, _) in BAD_INPUT.items():
        outs[name] = root / f"{name}.zarr"
        fill = {"out": outs[name], "a": base.a, "goto": base.goto, "missing": root / "missing.zarr"}
        commands[name] = [str(a).format(**fill) for a in args]
    hash_a = open_dataset(base.a).content_hash
    processes = ucap_many([commands[name] for name in IN_SUBPROCESS])
    results = {(name, "process"): result for name, result in zip(IN_SUBPROCESS, processes)}
    results.update({(name, "main"): run_main(args) for name, args in commands.items()})
    return results, outs, hash_a


@pytest.mark.parametrize("name,mode", [
    *(pytest.param(n, "main", marks=[]) for n in BAD_INPUT),
    *(pytest.param(n, "process", marks=[]) for n in IN_SUBPROCESS),
])
def test_bad_input_is_one_line_exit_2_and_leaves_nothing(name, mode, bad_input_results, base):
    results, outs, hash_a = bad_input_results
    out = outs[name]
    for leftover in (out, out.with_name(out.name + ".parts"), out.with_name(out.name + ".tmp")):
        assert not leftover.exists(), leftover
    # The dataset that was in the way is untouched.
    assert open_dataset(base.a).content_hash == hash_a
    assert not Path(str(base.a) + ".parts").exists()
    result = results[name, mode]
    assert result.stdout == ""
    assert_one_error_line(result, BAD_INPUT[name][1])


# --- info ------------------------------------------------------------------------------------


def test_info_json_reports_the_dataset(base):
    out = ucap_cli("data", "info", base.a, "--json")
    assert out.returncode == 0, out.stderr
    info = json.loads(out.stdout)
    ds = open_dataset(base.a)
    assert info["episodes"] == 120 and info["frames"] == int(ds.lengths.sum()) + 120
    assert info["agents"] == {"standard": 120}
    assert info["mean_length"] == pytest.approx(float(ds.lengths.mean()))
    assert info["max_length"] == int(ds.lengths.max()) and info["max_length"] >= 4
    assert info["unique_start_states"] == 120
    assert info["split"] == "train" and info["level"] == "goto-distractor" and info["kind"] == "episodes"
    assert info["seed_range"] == [int(ds.seeds.min()), int(ds.seeds.max())]
    assert info["checksums"] == "ok" and info["content_hash"] == ds.content_hash
    assert info["format_version"] == FORMAT_VERSION


def test_info_table_and_no_verify(base):
    table, quick = ucap_many([["data", "info", base.a], ["data", "info", base.a, "--json", "--no-verify"]])
    assert table.returncode == 0 and quick.returncode == 0
    rows = dict(line.split(None, 1) for line in table.stdout.strip().splitlines())
    assert rows["episodes"] == "120" and rows["checksums"] == "ok" and rows["unique_start_states"] == "120"
    assert "sources" not in rows  # None values are left out
    assert json.loads(quick.stdout)["checksums"] == "not checked"


def test_mix_and_examples_through_the_cli(base, tmp_path):
    mix, examples = tmp_path / "mix.zarr", tmp_path / "examples.zarr"
    made = ucap_many([["data", "mix", base.a, base.b, "--out", mix],
                      ["data", "examples", "--level", "goto", "--per-agent", "2", "--out", examples]])
    for result in made:
        assert result.returncode == 0, result.stderr
    assert made[0].stdout.strip() == str(mix) and made[1].stdout.strip() == str(examples)
    mix_info, ex_info = ucap_many([["data", "info", mix, "--json"], ["data", "info", examples, "--json"]])
    info = json.loads(mix_info.stdout)
    assert info["kind"] == "mix" and info["episodes"] == 160 and info["checksums"] == "ok"
    assert info["agents"] == {"standard": 120, "wsad": 40}
    assert info["sources"] == [str(Path(base.a).resolve()), str(Path(base.b).resolve())]
    assert not (mix / "frames").exists()
    info = json.loads(ex_info.stdout)
    assert info["episodes"] == 16 and info["split"] == "examples" and info["checksums"] == "ok"
    assert info["agents"] == {get_embodiment(a).name: 2 for a in range(8)}
    assert open_dataset(examples).lengths.tolist() == [n for n in (3, 2, 2, 5, 4, 9, 3, 6) for _ in range(2)]


# --- corruption through `ucap data info` -------------------------------------------------------


def _corrupt(base, root: Path, how: str) -> Path:
    path = root / f"{how}.zarr"
    if how == "missing-with-parts":
        run_blocks(BASE, root / f"{how}.zarr.parts", [0], workers=1)
        return path
    shutil.copytree(base.a, path)
    frames_chunk = next(p for p in (path / "frames" / "c").rglob("*") if p.is_file())
    meta_file = path / "zarr.json"
    meta = json.loads(meta_file.read_text())
    if how in ("flipped-frames", "flipped-frames-no-verify"):
        raw = bytearray(frames_chunk.read_bytes())
        for pos in range(len(raw) // 2, len(raw) // 2 + 4):
            raw[pos] ^= 0x5A
        frames_chunk.write_bytes(bytes(raw))
    elif how == "deleted-chunk":
        frames_chunk.unlink()
    elif how == "format-version":
        meta["attributes"]["format_version"] = FORMAT_VERSION + 1
    elif how == "not-complete":
        meta["attributes"]["complete"] = False
    elif how == "garbled-metadata":
        meta_file.write_text("{ garbled")
        return path
    meta_file.write_text(json.dumps(meta))
    return path


CORRUPTIONS = {
    "flipped-frames": "checksum mismatch in frames",
    "deleted-chunk": "chunk files",
    "format-version": f"format version {FORMAT_VERSION + 1}",
    "not-complete": "incomplete",
    "garbled-metadata": "not a readable ucap dataset",
    "missing-with-parts": "unfinished generation",
}


@pytest.fixture(scope="module")
def corruption_results(base, tmp_path_factory):
    root = tmp_path_factory.mktemp("corrupt")
    paths = {how: _corrupt(base, root, how) for how in [*CORRUPTIONS, "flipped-frames-no-verify"]}
    commands = [["data", "info", paths[how]] for how in CORRUPTIONS]
    commands.append(["data", "info", paths["flipped-frames-no-verify"], "--no-verify"])
    results = ucap_many(commands)
    return dict(zip([*CORRUPTIONS, "flipped-frames-no-verify"], results)), paths


@pytest.mark.parametrize("how", CORRUPTIONS)
def test_info_on_a_damaged_dataset_is_one_error_line(how, corruption_results):
    results, paths = corruption_results
    line = assert_one_error_line(results[how], CORRUPTIONS[how])
    assert str(paths[how]) in line
    try:  # the library agrees: it refuses to open the dataset with the CLI's message, or its check finds it
        problems = open_dataset(paths[how]).verify()
    except UcapError as error:
        assert str(error) in line
    else:
        assert problems and all(isinstance(p, str) and p for p in problems)


def test_info_no_verify_skips_checksums(corruption_results):
    results, _ = corruption_results
    result = results["flipped-frames-no-verify"]
    assert result.returncode == 0 and "not checked" in result.stdout


def test_info_on_a_damaged_episode_table_is_one_error_line(base, tmp_path):
    path = tmp_path / "table.zarr"
    shutil.copytree(base.a, path)
    chunk = next(p for p in (path / "episode_length" / "c").rglob("*") if p.is_file())
    raw = bytearray(chunk.read_bytes())
    raw[20] ^= 0xFF
    chunk.write_bytes(bytes(raw))
    assert_one_error_line(ucap_cli("data", "info", path))


# --- kill -9 and resume ---------------------------------------------------------------------------

BIG = GenerationConfig("goto-distractor", "standard", 600, block_size=15)  # 40 blocks


def test_kill_during_generation_then_resume(tmp_path):
    out = tmp_path / "big.zarr"
    parts = tmp_path / "big.zarr.parts"
    command = [sys.executable, "-m", "ucap.cli", *config_args(BIG), "--workers", "2", "--out", str(out)]
    proc = subprocess.Popen(command, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 240  # a safety net against a hang, not a timing requirement
        while len(list(parts.glob("block-*.npz"))) < 3:
            assert proc.poll() is None, f"generation ended before it could be killed: {proc.stderr.read()}"
            assert time.monotonic() < deadline, "no block appeared"
            time.sleep(0.01)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)  # the main process and its workers
        proc.communicate()
    assert proc.returncode == -signal.SIGKILL
    while True:  # wait for the workers to be gone too (reaped by init)
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            break
        assert time.monotonic() < deadline, "worker processes survived the kill"
        time.sleep(0.05)
    finished = sorted(parts.glob("block-*.npz"))
    assert 3 <= len(finished) < BIG.num_blocks, "kill the generation earlier: the test needs unfinished blocks"
    assert not out.exists()
    with pytest.raises(UcapError, match="unfinished generation"):
        open_dataset(out)
    # The same command finishes the job ...
    resumed = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    assert resumed.stdout.strip() == str(out)
    assert not parts.exists() and not (tmp_path / "big.zarr.tmp").exists()
    # ... with the dataset an uninterrupted run makes.
    reference = open_dataset(generate(BIG, tmp_path / "reference.zarr", workers=2))
    ds = open_dataset(out)
    assert ds.content_hash == reference.content_hash and ds.verify() == []
    assert np.array_equal(ds.seeds, reference.seeds) and np.array_equal(ds.start_hashes, reference.start_hashes)
    for i in (0, 299, 599):
        a, b = ds.episode(i), reference.episode(i)
        assert all(np.array_equal(a[k], b[k]) for k in ("frames", "directions", "actions", "rewards"))
    assert len(np.unique(ds.start_hashes)) == 600


#: Run the CLI, but SIGKILL the process at a precise moment of the assembly.
CRASH_SCRIPT = """
import os, signal, sys
import importlib
store = importlib.import_module("ucap.data.store")
generate = importlib.import_module("ucap.data.generate")
point = sys.argv[1]

def die(*args, **kwargs):
    os.kill(os.getpid(), signal.SIGKILL)

if point == "mid-write":  # after the first few arrays of the first block are written
    append, calls = store.DatasetWriter.append, []
    def counting_append(self, name, values):
        append(self, name, values)
        calls.append(name)
        if len(calls) == 6:
            die()
    store.DatasetWriter.append = counting_append
elif point == "before-rename":  # the temporary dataset is complete but not yet in place
    store._atomic_replace_dir = die
elif point == "before-cleanup":  # the dataset is in place, OUT.parts not yet removed
    assemble = generate.assemble
    def assemble_then_die(*args, **kwargs):
        assemble(*args, **kwargs)
        die()
    generate.assemble = assemble_then_die
from ucap.cli import main
sys.exit(main(sys.argv[2:]))
"""


@pytest.mark.parametrize("point", ["mid-write", "before-rename", "before-cleanup"])
def test_kill_during_assembly_then_resume(point, tmp_path, base):
    script = tmp_path / "crash.py"
    script.write_text(CRASH_SCRIPT)
    out = tmp_path / "out.zarr"
    parts, tmp = tmp_path / "out.zarr.parts", tmp_path / "out.zarr.tmp"
    args = [*config_args(BASE), "--workers", "2", "--out", out]
    crashed = ucap(script, point, *args)
    assert crashed.returncode == -signal.SIGKILL, crashed.stderr
    assert parts.exists() and len(list(parts.glob("block-*.npz"))) == BASE.num_blocks
    if point == "before-cleanup":
        assert not tmp.exists()
        assert open_dataset(out).content_hash == open_dataset(base.a).content_hash  # complete already
    else:
        assert tmp.exists() and not out.exists()
        with pytest.raises(UcapError, match="unfinished generation"):
            open_dataset(out)
        if point == "mid-write":  # a half-written directory is never taken for a dataset
            with pytest.raises(UcapError, match=r"is not a ucap dataset"):
                open_dataset(tmp)
    resumed = ucap_cli(*args)
    assert resumed.returncode == 0, resumed.stderr
    assert not parts.exists() and not tmp.exists()
    ds = open_dataset(out)
    assert ds.content_hash == open_dataset(base.a).content_hash and ds.verify() == []


# --- shards ------------------------------------------------------------------------------------


def test_shards_and_merge_through_the_cli(base, tmp_path):
    shard_dirs = [tmp_path / f"shard-{i}" for i in range(3)]
    made = ucap_many([[*config_args(BASE), "--workers", "1", "--shard", f"{i}/3", "--out", d]
                      for i, d in enumerate(shard_dirs)])
    for result in made:
        assert result.returncode == 0, result.stderr
    for d in shard_dirs:
        assert (d / "shard.json").exists() and len(list(d.glob("block-*.npz"))) == 2
    missing, foreign = ucap_many([
        ["data", "merge", shard_dirs[0], shard_dirs[2], "--out", tmp_path / "missing.zarr"],
        [*config_args(replace(BASE, seed=1)), "--workers", "1", "--shard", "1/3", "--out", tmp_path / "foreign"],
    ])
    assert_one_error_line(missing, "complete set")
    assert not (tmp_path / "missing.zarr").exists() and not (tmp_path / "missing.zarr.tmp").exists()
    assert foreign.returncode == 0, foreign.stderr
    mixed, merged = ucap_many([
        ["data", "merge", shard_dirs[0], tmp_path / "foreign", shard_dirs[2], "--out", tmp_path / "mixed.zarr"],
        ["data", "merge", *shard_dirs, "--out", tmp_path / "merged.zarr"],
    ])
    assert_one_error_line(mixed, "different settings")
    assert not (tmp_path / "mixed.zarr").exists()
    assert merged.returncode == 0, merged.stderr
    ds = open_dataset(tmp_path / "merged.zarr")
    single = open_dataset(base.a)
    assert ds.content_hash == single.content_hash and ds.verify() == []
    for i in (0, 59, 119):
        a, b = ds.episode(i), single.episode(i)
        assert all(np.array_equal(a[k], b[k]) for k in ("frames", "directions", "actions", "rewards"))
    again = ucap_cli("data", "merge", *shard_dirs, "--out", tmp_path / "merged.zarr")
    assert_one_error_line(again, "already exists")
