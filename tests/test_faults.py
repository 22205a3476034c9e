"""Faults: two writers of one output at once, stale locks, kill -9 at random moments and resume.

Writers race through threads held at a known point (deterministic: no
timing decides who wins); kills hit real processes at moments drawn from a
seeded generator.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace

import numpy as np
import pytest
import torch
from test_data_cli import BASE, config_args, ucap_cli

from ucap.core.errors import UcapError
from ucap.core.locks import lock_path, output_lock
from ucap.core.runtime import load_checkpoint
from ucap.data.generate import GenerationConfig, generate
from ucap.data.store import open_dataset
from ucap.train.il import ILTrainConfig, train_il

torch.set_num_threads(1)
SMALL = GenerationConfig("goto", "standard", 40, block_size=20)
REFUSED = "being written by another ucap process"


def race(first, second):
    """Run ``first(hold)`` in a thread, where ``hold()`` parks it inside its write until ``second()`` (this
    thread) is done; the outcome of each: its result or its exception."""
    inside, done, outcomes = threading.Event(), threading.Event(), {}

    def hold(*_):
        if not inside.is_set():
            inside.set()
            assert done.wait(120), "the second writer never finished"  # a safety net, not a timing requirement

    def run_first():
        try:
            outcomes["first"] = first(hold)
        except BaseException as error:  # noqa: BLE001 - reported to the test
            outcomes["first"] = error

    thread = threading.Thread(target=run_first)
    thread.start()
    assert inside.wait(120), "the first writer never started writing"
    try:
        outcomes["second"] = second()
    except BaseException as error:  # noqa: BLE001
        outcomes["second"] = error
    done.set()
    thread.join()
    return outcomes["first"], outcomes["second"]


def test_two_writers_of_one_dataset_one_wins_and_the_dataset_is_whole(tmp_path):
    out = tmp_path / "one.zarr"
    first, second = race(lambda hold: generate(SMALL, out, workers=1, progress=hold),
                         lambda: generate(replace(SMALL, seed=1), out, workers=1))
    assert first == out, first
    assert isinstance(second, UcapError) and REFUSED in str(second) and f"pid {os.getpid()}" in str(second)
    reference = open_dataset(generate(SMALL, tmp_path / "reference.zarr", workers=1))
    ds = open_dataset(out)
    assert ds.content_hash == reference.content_hash and ds.verify() == []
    assert not lock_path(out).exists()


def test_two_writers_of_one_run_one_wins_and_the_run_is_whole(tmp_path, monkeypatch):

    data = generate(SMALL, tmp_path / "data.zarr", workers=1)
    config = ILTrainConfig(data=str(data), out=str(tmp_path / "run"), steps=4, batch_size=16, channels=8,
                           encoder="hash", precision="fp32", log_every=1)
    import ucap.train.loop

    log = ucap.train.loop.Logger.log

    def first(hold):
        def held_log(self, record):
            hold()
            log(self, record)
        monkeypatch.setattr(ucap.train.loop.Logger, "log", held_log)
        return train_il(config, progress=False)

    winner, loser = race(first, lambda: train_il(replace(config, lr=0.5), progress=False))
    monkeypatch.undo()
    assert winner == tmp_path / "run", winner
    assert isinstance(loser, UcapError) and REFUSED in str(loser)
    reference = train_il(replace(config, out=str(tmp_path / "reference")), progress=False)
    a, b = (load_checkpoint(p / "last.pt", "ucap-il")["model"] for p in (winner, reference))
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert json.loads((winner / "config.json").read_text())["train"]["lr"] == config.lr


def _dead_pid() -> int:
    child = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True,
                           check=True)
    return int(child.stdout)


def test_a_stale_lock_is_taken_over_and_others_are_not(tmp_path, capsys):
    import socket

    out = tmp_path / "ds.zarr"
    lock = lock_path(out)
    lock.write_text(json.dumps({"pid": _dead_pid(), "host": socket.gethostname(), "since": "", "token": "old"}))
    assert generate(SMALL, out, workers=1) == out
    assert "took over the lock" in capsys.readouterr().err and not lock.exists()
    for holder in ({"pid": _dead_pid(), "host": "another-host"}, {"pid": 1, "host": socket.gethostname()}):
        lock.write_text(json.dumps(holder))  # a pid of another host cannot be checked; pid 1 runs
        with pytest.raises(UcapError, match=REFUSED):
            generate(replace(SMALL, seed=5), out, workers=1)
        assert json.loads(lock.read_text()) == holder
    lock.write_text("")  # a lock being created, or cut off: never taken for stale
    with pytest.raises(UcapError, match="still creating the lock"):
        generate(SMALL, out, workers=1)


@pytest.mark.parametrize("error", [UcapError("bad"), KeyboardInterrupt()])
def test_the_lock_is_released_on_errors_and_ctrl_c(tmp_path, error):
    out = tmp_path / "x.zarr"
    with pytest.raises(type(error)), output_lock(out):
        assert lock_path(out).exists()
        raise error
    assert not lock_path(out).exists()


def _holder(lock) -> int | None:
    try:
        return json.loads(lock.read_text())["pid"]
    except (OSError, ValueError, KeyError):
        return None


def kill_9_while_writing(command: list, lock, delay: float, ready) -> tuple[bool, str]:
    """Run ``command``, kill -9 its process group ``delay`` seconds after ``ready(pid, started)`` (so in the
    middle of its writing, not at start-up), and return whether it left its lock behind, and its stderr."""
    started = time.time()
    proc = subprocess.Popen([str(a) for a in command], start_new_session=True, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120  # a safety net against a hang, not a timing requirement
    while not ready(proc.pid, started) and proc.poll() is None:
        assert time.monotonic() < deadline, "the command never started writing"
        time.sleep(0.005)
    time.sleep(delay)
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)  # the process and its workers
    _, err = proc.communicate()
    return proc.returncode == -signal.SIGKILL and _holder(lock) == proc.pid, err


def interrupted_twice(command: list, lock, ready, seed: int, longest: float) -> None:
    """Kill ``command`` twice at random moments of its writing, then run it to the end; each run after a
    kill takes the stale lock over and says so."""
    left = False
    for delay in np.random.default_rng(seed).uniform(0.0, longest, size=2):
        stale, err = kill_9_while_writing(command, lock, delay, ready)
        assert ("took over the lock" in err) == left, err
        left = stale
    resumed = subprocess.run([str(a) for a in command], capture_output=True, text=True, timeout=300, check=False)
    assert resumed.returncode == 0, resumed.stderr
    assert ("took over the lock" in resumed.stderr) == left, resumed.stderr
    assert not lock.exists()


def test_kill_9_at_random_moments_of_generation_then_resume(tmp_path):
    config, out = replace(BASE, episodes=240), tmp_path / "ds.zarr"  # 12 blocks
    lock = lock_path(out)
    interrupted_twice([sys.executable, "-m", "ucap.cli", *config_args(config), "--workers", "2", "--out", out],
                      lock, lambda pid, started: _holder(lock) == pid, seed=7, longest=0.9)  # blocks or assembly
    reference = generate(config, tmp_path / "reference.zarr", workers=2)
    assert open_dataset(out).content_hash == open_dataset(reference).content_hash
    assert not out.with_name(out.name + ".parts").exists() and not out.with_name(out.name + ".tmp").exists()


def test_kill_9_at_random_moments_of_training_then_resume(tmp_path, monkeypatch):
    """Each kill comes after a checkpoint of that process; the run resumes to the weights and the log of an
    uninterrupted run."""
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    data = generate(SMALL, tmp_path / "data.zarr", workers=1)
    args = ["train", "il", "--data", data, "--steps", "60", "--batch-size", "16", "--channels", "8", "--encoder",
            "hash", "--precision", "fp32", "--ckpt-every", "5", "--val-every", "10", "--log-every", "2", "--quiet"]
    run = tmp_path / "run"
    last = run / "last.pt"

    def checkpointed(pid, started):
        with contextlib.suppress(FileNotFoundError):
            return last.stat().st_mtime > started
        return False

    with ThreadPoolExecutor(1) as pool:
        reference = pool.submit(ucap_cli, *args, "--out", tmp_path / "reference")
        interrupted_twice([sys.executable, "-m", "ucap.cli", *args, "--out", run, "--resume"], lock_path(run),
                          checkpointed, seed=11, longest=0.4)
        assert reference.result().returncode == 0, reference.result().stderr
    a, b = (load_checkpoint(p / "last.pt", "ucap-il") for p in (run, tmp_path / "reference"))
    assert a["step"] == b["step"] == 60 and all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])
    steps = [json.loads(line)["step"] for line in (run / "log.jsonl").read_text().splitlines()
             if "loss" in json.loads(line)]
    assert steps == list(range(2, 61, 2))


def test_a_pipeline_stage_is_locked_and_its_trainer_may_lock_the_same_directory(tmp_path):
    from ucap.experiments.stages import run_stage

    stage = tmp_path / "stages" / "il-1"
    holding, release = threading.Event(), threading.Event()

    def other_pipeline():  # another pipeline (here: another thread) is running this stage
        with output_lock(stage):
            holding.set()
            release.wait(120)

    thread = threading.Thread(target=other_pipeline)
    thread.start()
    assert holding.wait(120)
    try:
        with pytest.raises(UcapError, match=REFUSED):
            run_stage("il", {"level": "goto", "dataset": "x", "val": "x", "train": {}}, {"data": str(tmp_path)},
                      str(stage))
    finally:
        release.set()
        thread.join()
    with output_lock(stage):  # the thread that holds it (a stage) may take it again (its trainer)
        with output_lock(stage):
            assert lock_path(stage).exists()
        assert lock_path(stage).exists()
    assert not lock_path(stage).exists()


# --- signals: SIGTERM ends a run as Ctrl-C does; Ctrl-C is one line, workers included -------------------------

#: ``python -m ucap.cli`` with Ctrl-C handled as in a terminal, even where this test process was started with
#: SIGINT ignored (a background job of a non-interactive shell: Python then installs no KeyboardInterrupt).
CLI_AS_IN_A_TERMINAL = [sys.executable, "-c", "import runpy, signal, sys; signal.signal(signal.SIGINT, "
                        "signal.default_int_handler); sys.argv[0] = 'ucap'; runpy.run_module('ucap.cli', "
                        "run_name='__main__')"]


def _signal_when(command: list, ready, sig: int, group: bool = True) -> subprocess.CompletedProcess:
    """Run ``command`` in its own session, send ``sig`` to its process group (or to it alone) once
    ``ready()``, and wait."""
    proc = subprocess.Popen([str(a) for a in command], start_new_session=True, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120  # a safety net against a hang, not a timing requirement
    while not ready() and proc.poll() is None:
        assert time.monotonic() < deadline, "the command never got ready"
        time.sleep(0.01)
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, sig) if group else os.kill(proc.pid, sig)
    out, err = proc.communicate(timeout=120)
    return subprocess.CompletedProcess(command, proc.returncode, out, err)


def test_sigterm_ends_a_training_run_like_ctrl_c(tmp_path, monkeypatch):
    """It used to kill the process where it stood and leave the lock; now the run unwinds: one line, exit
    143, no lock, its last checkpoint whole, and --resume continues it."""
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    data = generate(SMALL, tmp_path / "data.zarr", workers=1)
    run = tmp_path / "run"
    args = [sys.executable, "-m", "ucap.cli", "train", "il", "--data", data, "--out", run, "--steps", "100000",
            "--batch-size", "16", "--channels", "8", "--encoder", "hash", "--precision", "fp32", "--ckpt-every", "2",
            "--val-every", "2", "--patience", "1000", "--quiet"]
    result = _signal_when(args, lambda: (run / "last.pt").exists(), signal.SIGTERM)
    assert result.returncode == 143 and result.stderr == "ucap: terminated\n", result.stderr[-2000:]
    assert not lock_path(run).exists()
    step = load_checkpoint(run / "last.pt", "ucap-il")["step"]
    resumed = train_il(ILTrainConfig(data=str(data), out=str(run), steps=step + 2, batch_size=16, channels=8,
                                     encoder="hash", precision="fp32", ckpt_every=2, val_every=2, patience=1000),
                       resume=True, progress=False)
    assert load_checkpoint(resumed / "last.pt", "ucap-il")["step"] == step + 2


@pytest.mark.parametrize("sig,code,line", [(signal.SIGINT, 130, "ucap: interrupted\n"),
                                           (signal.SIGTERM, 143, "ucap: terminated\n")])
def test_a_signal_during_parallel_generation_is_one_line(tmp_path, sig, code, line):
    """Ctrl-C reaches every process of the group: the workers used to print ``Process ForkPoolWorker-1:`` and
    a traceback each; they leave it to the parent now."""
    out = tmp_path / "ds.zarr"
    parts = out.with_name(out.name + ".parts")
    args = [*CLI_AS_IN_A_TERMINAL, "data", "generate", "--level", "goto", "--agent", "standard",
            "--episodes", "20000", "--block-size", "20", "--workers", "2", "--out", out, "--quiet"]
    result = _signal_when(args, lambda: parts.exists() and any(parts.glob("block-*.npz")), sig)
    assert result.returncode == code and result.stderr == line, result.stderr[-2000:]
    assert not lock_path(out).exists()



@pytest.mark.parametrize("sig,code,err", [(signal.SIGKILL, 1, "ucap: error: a data-generation worker died (exit "
                                                               "code -9)"),
                                           (signal.SIGINT, 130, "ucap: interrupted\n")])
def test_a_killed_generation_worker_is_one_line_and_keeps_the_blocks_written(tmp_path, sig, code, err):
    """kill -9 of one worker (the OOM killer's way): the parent reports it and stops the others, instead of
    waiting forever for blocks that will never come; the blocks written survive for the re-run. A Ctrl-C that
    reached a worker alone ends the command as a Ctrl-C does."""
    out = tmp_path / "ds.zarr"
    parts = out.with_name(out.name + ".parts")
    args = [*CLI_AS_IN_A_TERMINAL, "data", "generate", "--level", "goto", "--agent", "standard",
            "--episodes", "20000", "--block-size", "20", "--workers", "2", "--out", str(out), "--quiet"]
    proc = subprocess.Popen(args, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120  # a safety net against a hang, not a timing requirement
    while not (parts.exists() and any(parts.glob("block-*.npz"))):
        assert proc.poll() is None and time.monotonic() < deadline, "the command never got ready"
        time.sleep(0.01)
    children = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split()
    assert len(children) == 2, children
    os.kill(int(children[0]), sig)
    _, stderr = proc.communicate(timeout=120)
    assert stderr.count("\n") == 1 and proc.returncode == code and stderr.startswith(err), stderr[-2000:]
    assert not lock_path(out).exists() and any(parts.glob("block-*.npz"))
    assert subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True).returncode == 1  # none left
