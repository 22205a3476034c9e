"""Reliability, fourth pass: every byte a command trusts is covered by a digest, ucap recognises its own
outputs by the marker it writes, every writer takes its output's lock, and what used to be a traceback, a
silent acceptance or a leftover is one ``ucap: error:`` line with nothing written (issue 55).

One small world (a goto dataset, its shards, a two-step IL run, a dynamics model) is shared by the module.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
import zarr
from conftest import error_exit_code, run_main

from ucap.core.errors import UcapError
from ucap.core.locks import lock_path
from ucap.core.runtime import load_checkpoint, save_checkpoint
from ucap.data.generate import GenerationConfig, generate
from ucap.data.store import open_dataset, write_mix

torch.set_num_threads(1)

GOTO = GenerationConfig("goto", "standard", 40, block_size=20)
IL = ["train", "il", "--steps", "2", "--batch-size", "16", "--channels", "8", "--val-every", "2", "--ckpt-every",
      "2", "--encoder", "hash", "--precision", "fp32", "--quiet"]


def one_line(result, needle: str, code: int | None = None) -> str:
    """The single ``ucap: error:`` line of ``result``, holding ``needle``, with the exit status of its kind."""
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("ucap: error:") and needle in lines[0], result.stderr[-2000:]
    assert result.returncode == error_exit_code(lines[0]) == (code or error_exit_code(lines[0]))
    assert result.stdout == ""
    return lines[0]


def snapshot(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(Path(root).rglob("*")) if p.is_file()}


def edit_attrs(path: Path, change) -> None:
    meta = json.loads((path / "zarr.json").read_text())
    change(meta["attributes"])
    (path / "zarr.json").write_text(json.dumps(meta))


def edit_json(path: Path, change) -> None:
    record = json.loads(path.read_text())
    change(record)
    path.write_text(json.dumps(record))


@pytest.fixture(scope="module")
def w(tmp_path_factory):
    root = tmp_path_factory.mktemp("reliability")
    w = {"root": root, "goto": generate(GOTO, root / "goto.zarr", workers=1)}
    w["test"] = generate(replace(GOTO, split="test", episodes=10, block_size=10), root / "test.zarr", workers=1)
    w["val"] = generate(replace(GOTO, split="val", episodes=10, block_size=10), root / "val.zarr", workers=1)
    w["gd"] = generate(replace(GOTO, level="goto-distractor", split="val", episodes=10, block_size=10),
                       root / "gd.zarr", workers=1)
    for i in range(2):
        w[f"shard{i}"] = generate(GOTO, root / f"shard-{i}", workers=1, shard=f"{i}/2")
    w["il"] = root / "il"
    assert run_main([*IL, "--data", w["goto"], "--out", w["il"]]).returncode == 0
    w["dyn"] = root / "dyn"
    assert run_main(["train", "dynamics", "--data", w["goto"], "--out", w["dyn"], "--quiet"]).returncode == 0
    return w


def copy(w, name: str, tmp_path: Path) -> Path:
    return Path(shutil.copytree(w[name], tmp_path / Path(w[name]).name))


# --- 1. one digest per file, covering all it holds --------------------------------------------------------

def _edited_checkpoint(w, tmp_path, change, drop=()) -> Path:
    ckpt = torch.load(Path(w["il"]) / "best.pt", weights_only=True)
    change(ckpt)
    for key in drop:
        ckpt.pop(key)
    torch.save(ckpt, tmp_path / "best.pt")
    return tmp_path / "best.pt"


@pytest.mark.parametrize("name,change,drop,needle", [
    ("level-edited", lambda c: c.update(level="goto-distractor"), (), "level, missions or configs"),
    ("missions-reversed", lambda c: c.update(missions=c["missions"][::-1]), (), "level, missions or configs"),
    ("embodiments-edited", lambda c: c.update(embodiments=[]), (), "level, missions or configs"),
    ("digest-deleted", lambda c: c.update(level="goto-distractor"), ("sha256",), "checksum (sha256) is missing"),
])
def test_a_checkpoint_digest_covers_its_level_missions_and_config(w, tmp_path, name, change, drop, needle):
    assert "missions" in torch.load(Path(w["il"]) / "best.pt", weights_only=True)
    path = _edited_checkpoint(w, tmp_path, change, drop)
    with pytest.raises(UcapError, match=needle.replace("(", r"\(").replace(")", r"\)")):
        load_checkpoint(path, "ucap-il")
    result = run_main(["evaluate", "--level", "goto", "--policy", path, "--episodes", "1", "--quiet"])
    one_line(result, "is corrupted")


def test_a_checkpoint_from_before_content_digests_loads_with_one_note(w, tmp_path, capsys):
    path = _edited_checkpoint(w, tmp_path, lambda c: None, drop=("sha256", "sealed"))
    for _ in range(2):
        load_checkpoint(path, "ucap-il")
    assert capsys.readouterr().err.count("predates checksums of its level, missions and configs") == 1


def test_a_dataset_whose_attribute_digest_was_deleted_is_refused(w, tmp_path):
    path = copy(w, "goto", tmp_path)
    edit_attrs(path, lambda a: (a.update(level="goto-distractor"), a.pop("attrs_sha256")))
    one_line(run_main(["data", "info", path]), "(attrs_sha256) is missing")


def test_a_dataset_from_before_attribute_digests_opens_with_one_note(w, tmp_path, capsys):
    path = copy(w, "goto", tmp_path)
    edit_attrs(path, lambda a: (a.pop("attrs_sha256"), a.pop("sealed")))
    for _ in range(2):
        open_dataset(path)
    assert capsys.readouterr().err.count("predates checksums") == 1


@pytest.mark.parametrize("name,change,needle", [
    ("a-list", lambda m: [], "is not a shard manifest"),
    ("no-config", lambda m: {k: v for k, v in m.items() if k not in ("config", "sha256", "sealed")}, "is damaged"),
    ("string-shard-numbers", lambda m: {**{k: v for k, v in m.items() if k not in ("sha256", "sealed")},
                                        "shard": ["0", "2"]}, "is damaged"),
    ("edited", lambda m: {**m, "blocks": [5]}, "is corrupted"),
    ("digest-deleted", lambda m: {k: v for k, v in m.items() if k != "sha256"}, "checksum (sha256) is missing"),
])
def test_a_damaged_shard_manifest_is_one_line(w, tmp_path, name, change, needle):
    shard = copy(w, "shard0", tmp_path)
    (shard / "shard.json").write_text(json.dumps(change(json.loads((shard / "shard.json").read_text()))))
    one_line(run_main(["data", "merge", shard, w["shard1"], "--out", tmp_path / "m.zarr"]), needle)
    assert sorted(p.name for p in tmp_path.iterdir()) == [shard.name]


def test_reports_and_stage_records_are_sealed(w, tmp_path):
    from ucap.core.digests import write_json_atomic
    from ucap.experiments.stages import read_record

    report = tmp_path / "r.json"
    args = ["evaluate", "--level", "goto", "--expert", "--episodes", "1", "--out", report, "--quiet"]
    assert run_main(args).returncode == 0 and json.loads(report.read_text())["format"] == "ucap-evaluation-report"
    edit_json(report, lambda r: r.update(level="goto-distractor"))  # edited: no longer a report ucap replaces
    one_line(run_main([*args, "--force"]), "is not a ucap evaluation report")
    record = write_json_atomic(tmp_path / "stage.json", {"kind": "evaluate", "result": {"standard": 1.0}})
    assert read_record(record)["result"]
    edit_json(record, lambda r: r["result"].update(standard=0.0))
    with pytest.raises(UcapError, match="stage.json is corrupted"):
        read_record(record)


# --- 2. ownership by a marker ucap writes -----------------------------------------------------------------

def test_evaluate_force_never_replaces_a_users_json_that_has_a_reports_keys(tmp_path):
    mine = tmp_path / "myreport.json"
    mine.write_text('{"level": "goto", "results": {"mine": 1}}')
    result = run_main(["evaluate", "--level", "goto", "--expert", "--episodes", "1", "--out", mine, "--force",
                       "--quiet"])
    one_line(result, "is not a ucap evaluation report")
    assert mine.read_text() == '{"level": "goto", "results": {"mine": 1}}' and len(list(tmp_path.iterdir())) == 1


def test_reproduce_never_adopts_a_users_folder_with_an_empty_stages(tmp_path):
    mine = tmp_path / "mine"
    (mine / "stages").mkdir(parents=True)
    (mine / "table1.md").write_text("my table")
    (mine / "notes.txt").write_text("my notes")
    before = snapshot(mine)
    one_line(run_main(["reproduce", "table1", "--preset", "demo", "--out", mine]), "not a ucap reproduce directory")
    assert snapshot(mine) == before and sorted(p.name for p in mine.iterdir()) == ["notes.txt", "stages", "table1.md"]


def test_a_results_directory_is_marked_and_an_edited_marker_refused(tmp_path):
    from ucap.experiments.stages import RESULTS_MARKER, check_results_dir, claim_results_dir

    claim_results_dir(tmp_path / "run")
    (tmp_path / "run" / "table1.md").write_text("written by the run")
    check_results_dir(tmp_path / "run")  # its own: accepted
    edit_json(tmp_path / "run" / RESULTS_MARKER, lambda m: m.update(format="mine"))
    with pytest.raises(UcapError, match="is corrupted"):
        check_results_dir(tmp_path / "run")


def test_train_dynamics_takes_its_outputs_lock(w, tmp_path):
    out = tmp_path / "D"
    lock = lock_path(out)
    lock.write_text(json.dumps({"pid": 1, "host": __import__("socket").gethostname(), "since": "now", "token": "x"}))
    one_line(run_main(["train", "dynamics", "--data", w["goto"], "--out", out, "--quiet"]),
             "being written by another ucap process (pid 1")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["D.lock"]


# --- 3. the dynamics model is validated like the other models --------------------------------------------

@pytest.mark.parametrize("name,args,needle", [
    ("data-empty", ["--data", ""], "--data names no dataset"),
    ("data-commas", ["--data", " , "], "--data names no dataset"),
    ("out-inside-the-dataset", ["--data", "{goto}", "--out", "{goto}/dyn"], "inside"),
    ("val-of-another-level", ["--data", "{goto}", "--val-data", "{gd}"], "is from goto-distractor"),
    ("val-on-test-layouts", ["--data", "{goto}", "--val-data", "{test}"], "test layouts"),
    ("val-is-the-training-data", ["--data", "{goto}", "--val-data", "{goto}"], "shares 40 layouts"),
    ("data-on-test-layouts", ["--data", "{goto},{test}"], "test layouts"),
])
def test_train_dynamics_refuses_what_other_trainers_refuse(w, tmp_path, name, args, needle):
    before = snapshot(w["goto"])
    args = [a.format(**w) for a in args]
    out = [] if "--out" in args else ["--out", str(tmp_path / "dyn")]
    one_line(run_main(["train", "dynamics", *args, *out, "--quiet"]), needle)
    assert not (tmp_path / "dyn").exists() and snapshot(w["goto"]) == before
    assert not (Path(w["goto"]) / "dyn").exists()


def test_train_dynamics_on_a_full_disk_leaves_nothing(w, tmp_path, monkeypatch):
    real = Path.write_text

    def full(self, *args, **kwargs):
        if self.name.endswith(".tmp"):
            real(self, "{")
            raise OSError(28, "No space left on device", str(self))
        return real(self, *args, **kwargs)

    monkeypatch.setattr(Path, "write_text", full)
    one_line(run_main(["train", "dynamics", "--data", w["goto"], "--out", tmp_path / "dyn", "--quiet"]),
             "No space left on device")
    assert list(tmp_path.iterdir()) == []


def _dynamics_json(w, tmp_path, change, unseal: bool = False) -> Path:
    path = tmp_path / "dynamics.json"
    record = json.loads((Path(w["dyn"]) / "dynamics.json").read_text())
    if unseal:  # as a file from before digests
        record.pop("sha256"), record.pop("sealed")
    change(record)
    path.write_text(json.dumps(record))
    return path


def _set_first(table: str, index, value):
    def change(record):
        entry = record[table][0]
        for i in index[:-1]:
            entry = entry[i]
        entry[index[-1]] = value
    return change


@pytest.mark.parametrize("name,change,unseal,needle", [
    ("level-edited", lambda r: r["meta"].update(level="goto-distractor"), False, "is corrupted"),
    ("tables-emptied", lambda r: r.update(motion=[], stay=[]), False, "is corrupted"),
    ("digest-deleted", lambda r: r.pop("sha256"), False, "checksum (sha256) is missing"),
    ("string-primitive-id", _set_first("motion", (0, 0), "x"), True, "damaged dynamics model"),
    ("two-element-offsets", _set_first("motion", (1, 0, 0), [1, 0]), True, "damaged dynamics model"),
    ("teleporting-move", _set_first("motion", (1, 0, 0), [5, 0, 0]), True, "more than one cell"),
    ("heading-9", _set_first("motion", (0, 1), 9), True, "heading 9 outside 0-3"),
    ("tables-emptied-unsealed", lambda r: r.update(motion=[], stay=[]), True, "knows no action"),
    ("not-an-object", lambda r: r.clear(), True, "not a ucap dynamics model"),
])
def test_a_damaged_dynamics_model_is_one_line(w, tmp_path, capsys, name, change, unseal, needle):
    from ucap.models.dynamics import LearnedDynamics

    path = _dynamics_json(w, tmp_path, change, unseal)
    with pytest.raises(UcapError, match=needle.replace("(", r"\(").replace(")", r"\)")):
        LearnedDynamics.load(path)
    assert capsys.readouterr().err == ""  # no note before the error


def test_a_dynamics_model_from_before_digests_loads_with_one_note(w, tmp_path, capsys):
    from ucap.models.dynamics import LearnedDynamics

    path = _dynamics_json(w, tmp_path, lambda r: None, unseal=True)
    assert LearnedDynamics.load(path).level == "goto" and LearnedDynamics.load(path).level == "goto"
    assert capsys.readouterr().err.count("predates checksums") == 1


def test_evaluation_names_the_primitives_the_dynamics_model_does_not_know(w, capsys):
    from ucap.act.methods import Method
    from ucap.core.embodiments import get_embodiment
    from ucap.models.dynamics import LearnedDynamics

    method = Method("ucap", lambda: None, {}, LearnedDynamics.load(w["dyn"]))  # fit on standard alone
    method.note_unknown_actions([get_embodiment("standard")])
    assert capsys.readouterr().err == ""
    method.note_unknown_actions([get_embodiment("standard"), get_embodiment("wsad")])
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("ucap: note:") and "wsad: right_move, down_move, left_move, up_move" \
        in err[0] and "standard" not in err[0]


# --- 4. splits stay split ---------------------------------------------------------------------------------

def test_training_refuses_test_layouts_and_validation_on_its_own_layouts(w, tmp_path):
    write_mix([w["goto"], w["test"]], tmp_path / "with-test.zarr")
    for data, needle in ((w["test"], "10 episodes on test layouts"), (tmp_path / "with-test.zarr", "test layouts")):
        one_line(run_main([*IL, "--data", data, "--out", tmp_path / "run"]), needle)
    one_line(run_main([*IL, "--data", w["goto"], "--val-data", w["test"], "--out", tmp_path / "run"]),
             "--val-data")
    one_line(run_main([*IL, "--data", w["goto"], "--val-data", w["goto"], "--out", tmp_path / "run"]),
             "shares 40 layouts with --data")
    for trainer in (["train", "ivd", "--agent", "standard"], ["train", "planner", "--preset", "tiny"],
                    ["finetune", "il", "--from", w["il"], "--agent", "standard"]):
        one_line(run_main([*trainer, "--data", w["test"], "--out", tmp_path / "run", "--steps", "1", "--quiet"]),
                 "10 episodes on test layouts")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["with-test.zarr"]


def test_a_mix_holds_each_episode_once(w, tmp_path):
    twin = copy(w, "goto", tmp_path)
    one_line(run_main(["data", "mix", w["goto"], twin, "--out", tmp_path / "m.zarr"]), "the same content hash")
    other = generate(replace(GOTO, episodes=20), tmp_path / "first-20.zarr", workers=1)  # the first 20 layouts
    one_line(run_main(["data", "mix", w["goto"], other, "--out", tmp_path / "m.zarr"]), "hold 20 episodes twice")
    assert not (tmp_path / "m.zarr").exists()


# --- 5. tracebacks and leftovers: one line, nothing left ---------------------------------------------------

def _loop(tmp_path: Path) -> Path:
    (tmp_path / "loopA").symlink_to(tmp_path / "loopB")
    (tmp_path / "loopB").symlink_to(tmp_path / "loopA")
    return tmp_path / "loopA"


@pytest.mark.parametrize("name,args", [
    ("generate", ["data", "generate", "--level", "goto", "--agent", "standard", "--episodes", "5", "--out", "{loop}",
                  "--quiet"]),
    ("train-il-under", [*IL, "--data", "{goto}", "--out", "{loop}/run"]),
    ("evaluate", ["evaluate", "--level", "goto", "--expert", "--episodes", "1", "--out", "{loop}/r.json", "--quiet"]),
])
def test_an_out_through_a_symlink_loop_is_one_line(w, tmp_path, name, args):
    loop = _loop(tmp_path)
    one_line(run_main([a.format(**w, loop=loop) for a in args]), "a loop of links")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["loopA", "loopB"]


def test_an_over_long_agent_name_leaves_no_directory(w, tmp_path):
    name = "a" * 251
    data = generate(replace(GOTO, agent=f"{name}=forward,left,right", episodes=4, block_size=4),
                    tmp_path / "long.zarr", workers=1)
    one_line(run_main(["train", "ivd", "--data", data, "--agent", "all", "--out", tmp_path / "ivds", "--steps", "1",
                       "--batch-size", "4", "--quiet"]), "is longer than 249 bytes")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["long.zarr"]


def test_a_full_disk_while_saving_a_checkpoint_is_one_line_and_leaves_no_tmp(tmp_path, monkeypatch):
    def short_write(payload, path):
        Path(path).write_bytes(b"PK")
        raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 20224 vs 20118")

    monkeypatch.setattr(torch, "save", short_write)
    with pytest.raises(UcapError, match="is the disk full"):
        save_checkpoint(tmp_path / "last.pt", {"format": "ucap-il", "w": torch.zeros(2)})
    assert list(tmp_path.iterdir()) == []


def test_a_window_larger_than_the_grid_is_refused_before_any_work(w, tmp_path):
    planner = ["train", "planner", "--data", w["goto"], "--out", tmp_path / "p", "--preset", "tiny", "--steps", "1",
               "--encoder", "hash", "--quiet"]
    one_line(run_main([*planner, "--window", "1000"]), "<= 64", 2)
    one_line(run_main([*planner, "--window", "20"]), "--window 20 is larger than the grid (8x8)")
    assert list(tmp_path.iterdir()) == []


# --- the other silent cases ---------------------------------------------------------------------------------

def test_an_empty_train_agents_is_refused(tmp_path):
    one_line(run_main(["reproduce", "table1", "--preset", "demo", "--train-agents", "", "--out", tmp_path / "r"]),
             "--train-agents names no agent")
    assert list(tmp_path.iterdir()) == []


def test_booleans_are_neither_primitives_nor_agents(fresh_registry):
    import gymnasium

    from ucap.core.embodiments import register_embodiment
    from ucap.world.envs import get_level

    with pytest.raises(UcapError, match="not True"):
        register_embodiment("x", [True, False])
    with pytest.raises(UcapError, match="not True"):
        gymnasium.make(get_level("goto").gym_id, agent=True)


def test_a_dataset_is_never_written_inside_another(w):
    before = snapshot(w["goto"])
    one_line(run_main(["data", "generate", "--level", "goto", "--agent", "standard", "--episodes", "5", "--out",
                       f"{w['goto']}/inner.zarr", "--quiet"]), "is inside the dataset")
    assert snapshot(w["goto"]) == before


# --- requests bounded before any work; stage workers end cleanly ---------------------------------------------

@pytest.mark.parametrize("name,args,needle", [
    ("il-channels", [*IL, "--data", "{goto}", "--channels", "10000000"], "<= 1024"),
    ("ivd-channels", ["train", "ivd", "--data", "{goto}", "--agent", "standard", "--channels", "1000000"], "<= 1024"),
    ("ivd-blocks", ["train", "ivd", "--data", "{goto}", "--agent", "standard", "--blocks", "100000"], "<= 64"),
    ("distill-nfe", ["train", "planner", "--data", "{goto}", "--distill", "{il}", "--distill-nfe", "1000000"],
     "<= 1000"),
    ("per-agent", ["data", "examples", "--level", "goto", "--per-agent", "1000000000000"], "<= 1000"),
    ("budget", ["render", "--level", "goto", "--expert", "--budget", "1000000000000"], "<= 1000"),
    ("seeds", ["reproduce", "table1", "--preset", "demo", "--seeds", "1000000", "--write-only"], "<= 64"),
])
def test_size_options_are_bounded_before_any_work(w, tmp_path, name, args, needle):
    """--blocks 100000 built modules for minutes, --channels 10**7 was an allocation traceback, --distill-nfe and
    --seeds hung, --per-agent searched for minutes and --budget let a GIF grow without end."""
    out = tmp_path / ("out.gif" if name == "budget" else "out")
    one_line(run_main([*[a.format(**w) for a in args], "--out", out]), needle, 2)
    assert list(tmp_path.iterdir()) == []


def test_a_model_too_big_for_the_memory_is_refused_before_it_is_built(w, tmp_path, monkeypatch):
    monkeypatch.setattr("ucap.core.resources.available_memory", lambda: 1000)
    one_line(run_main(["train", "ivd", "--data", w["goto"], "--agent", "standard", "--out", tmp_path / "ivd",
                       "--steps", "1", "--quiet"]), "more than 80% of the 1 KB available; lower --channels or --blocks")
    one_line(run_main([*IL, "--data", w["goto"], "--out", tmp_path / "il"]), "lower --channels")
    assert list(tmp_path.iterdir()) == []


def test_minari_export_and_import_take_their_outputs_lock_and_never_write_inside_a_dataset(w, tmp_path):
    before = snapshot(w["goto"])
    export = ["data", "export", "--format", "minari", w["goto"], "--id", "ucap/goto/x-v0"]
    one_line(run_main([*export, "--out", w["goto"]]), "is inside the dataset")
    assert snapshot(w["goto"]) == before
    (tmp_path / "ucap" / "goto").mkdir(parents=True)
    lock_path(tmp_path / "ucap" / "goto" / "x-v0").write_text(json.dumps(
        {"pid": 1, "host": __import__("socket").gethostname(), "since": "now", "token": "x"}))
    one_line(run_main([*export, "--out", tmp_path]), "being written by another ucap process (pid 1")
    assert [p.name for p in (tmp_path / "ucap" / "goto").iterdir()] == ["x-v0.lock"]
    from ucap.data.minari import export_minari

    exported = export_minari(w["goto"], tmp_path / "minari")
    lock_path(tmp_path / "back.zarr").write_text(json.dumps(
        {"pid": 1, "host": __import__("socket").gethostname(), "since": "now", "token": "x"}))
    one_line(run_main(["data", "import", "--format", "minari", exported, "--out", tmp_path / "back.zarr"]),
             "being written by another ucap process (pid 1")
    assert not (tmp_path / "back.zarr").exists()


def test_a_stage_worker_starts_with_unnamed_locks_and_unwinds_on_sigterm():
    """Libraries in a stage worker (tqdm's write lock, numcodecs' Blosc mutex) made named semaphores of its
    forkserver context, which a worker stopped by SIGTERM never unlinked: `ucap reproduce` then ended with a
    resource-tracker warning after `ucap: terminated`."""
    import subprocess
    import sys

    script = ("import multiprocessing as mp, signal, os\n"
              "mp.set_start_method('forkserver', force=True)\n"
              "from ucap.experiments import executor\n"
              "executor._start_worker(mp.get_context('fork').Value('i', 0), [], os.getppid())\n"
              "from tqdm import tqdm\n"
              "import numcodecs.blosc as blosc\n"
              "tqdm(total=1, disable=True)\n"
              "print(tqdm.get_lock().mp_lock._semlock.name, blosc.get_mutex()._semlock.name,\n"
              "      signal.getsignal(signal.SIGTERM) is executor._terminated)\n")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert done.stdout.split() == ["None", "None", "True"], done.stderr[-2000:]


def test_a_signal_while_a_stage_worker_starts_is_raised_once_it_has_started():
    """SIGTERM inside the pool's Process.start left a worker the pipeline did not know of: it started after the
    pipeline had gone and printed a traceback. The signal now waits for the submission, then is raised."""
    import os
    import signal

    from ucap.cli import Terminated, _sigterm_as_interrupt
    from ucap.experiments.executor import _signals_deferred

    done = []
    with _sigterm_as_interrupt(), pytest.raises(Terminated):
        with _signals_deferred():
            os.kill(os.getpid(), signal.SIGTERM)
            done.append("submitted")
    assert done == ["submitted"]


@pytest.mark.parametrize("key,value,needle", [
    ("actions", 99, "episode 0 holds an action outside 0..18"),
    ("observations/image", 200, "first frame and mission do not match its start_hash"),
    ("actions", 1, "do not match the digest recorded at export"),
], ids=["action-99", "image-code-200", "another-action"])
def test_a_minari_import_compares_the_episodes_with_their_recorded_digest(w, tmp_path, key, value, needle):
    """An edited HDF5 (action 99, image code 200, or a plausible other action) imported with "checksums ok"."""
    import h5py

    from ucap.data.minari import export_minari

    exported = export_minari(w["goto"], tmp_path / "minari")
    with h5py.File(exported / "data" / "main_data.hdf5", "r+") as f:
        node = f[sorted(f.keys())[0]]
        for part in key.split("/"):
            node = node[part]
        array = node[()]
        array.flat[0] = value if array.flat[0] != value else value + 1
        node[...] = array
    one_line(run_main(["data", "import", "--format", "minari", exported, "--out", tmp_path / "back.zarr"]),
             needle)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["minari"]


def test_every_test_docs_reliability_names_exists():
    """docs/reliability.md names, for each guarantee, the test that checks it: each name must be a test (or a
    case of a table) that exists, so that the page cannot promise what nothing checks."""
    import fnmatch
    import re

    root = Path(__file__).parent
    page = (root.parent / "docs" / "reliability.md").read_text()
    sources = "\n".join(p.read_text() for p in root.glob("test_*.py"))
    tests = set(re.findall(r"^def (test_\w+)", sources, re.M))
    quoted = set(re.findall(r'"([a-z0-9][a-z0-9-]*)"', sources))
    names = set(re.findall(r"`([a-z0-9_*-]+)`", page))
    missing = sorted(n for n in names if n.startswith("test_") and n not in tests)
    cases = sorted(n for n in names if "-" in n and not n.startswith("-") and not n.startswith("test_")
                   and not fnmatch.filter(quoted, n))
    assert not missing and not cases, (missing, cases)


def test_a_sigterm_while_the_command_line_is_parsed_is_one_line(monkeypatch):
    """The parser imports torch (seconds): SIGTERM then used to kill the process with no word."""
    import ucap.cli as cli

    def terminated(command):
        raise cli.Terminated

    monkeypatch.setattr(cli, "build_parser", terminated)
    result = run_main(["train", "planner", "--data", "x", "--out", "y"])
    assert (result.returncode, result.stderr, result.stdout) == (143, "ucap: terminated\n", "")
