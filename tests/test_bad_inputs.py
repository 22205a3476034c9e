"""Every bad input is one clear error: no traceback, no silent acceptance, nothing left behind.

A table of command lines, one per mistake, grouped by class (outputs another
process is writing, unbounded or impossible requests, settings that would
be silently accepted, what used to end in a traceback), run through
``ucap.cli.main`` in this process; each must end with the exit status of its
kind and one ``ucap: error:`` line holding a needle that says what is wrong.
Library calls get the same checks (``LIBRARY``). The rest of the module covers
what a table cannot: leftovers and logs of failed or resumed runs.
"""

from __future__ import annotations

import importlib
import json
import math
import shutil
import socket
import subprocess
import sys
from dataclasses import dataclass, replace
from pathlib import Path

import pytest
import torch
import zarr
from conftest import error_exit_code, run_main

from ucap.baselines import ILTrainConfig, train_il
from ucap.data.generate import Block, GenerationConfig, block_path, check_resources, generate, run_blocks
from ucap.data.store import open_dataset
from ucap.errors import UcapError
from ucap.ivd import IVDTrainConfig, train_ivd
from ucap.locks import lock_path
from ucap.methods import InferenceConfig, build_method
from ucap.planner.train import TrainConfig, apply_preset, train_planner
from ucap.training import load_checkpoint

torch.set_num_threads(1)

GOTO = GenerationConfig("goto", "standard", 40, block_size=20)
COMMON = ["--encoder", "hash", "--precision", "fp32", "--quiet"]
IL = ["train", "il", "--data", "{goto}", "--out", "{il_run}", "--steps", "2", "--batch-size", "16", "--channels", "8",
      "--val-every", "2", "--ckpt-every", "2", "--log-every", "1", *COMMON]
IVD = ["train", "ivd", "--data", "{goto}", "--out", "{ivd_run}", "--agent", "standard", "--steps", "2",
       "--batch-size", "16", "--channels", "8", "--val-every", "2", "--ckpt-every", "2", "--precision", "fp32",
       "--quiet"]
PLANNER = ["train", "planner", "--data", "{goto}", "--out", "{planner_run}", "--preset", "tiny", "--steps", "2",
           "--batch-size", "8", "--val-batches", "1", "--val-every", "2", "--ckpt-every", "2", *COMMON]


def with_out(args: list[str], out: str = "{out}") -> list[str]:
    """``args`` writing to ``out`` instead."""
    return [out if previous == "--out" else a for previous, a in zip(["", *args], args)]


def hold_lock(out: Path) -> Path:
    """A lock on ``out`` held by a process that runs for sure: pid 1 of this host."""
    path = lock_path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"pid": 1, "host": socket.gethostname(), "since": "always", "token": "init"}))
    return path


def build_world(root: Path) -> dict[str, str]:
    """The datasets, runs and damaged or locked paths the table refers to, by template name."""
    w = {name: root / name for name in ("file", "locked", "cases")}
    w["missing"] = root / "missing.zarr"
    w["file"].write_text("a regular file\n")
    w["goto"] = generate(GOTO, root / "goto.zarr", workers=1)
    w["gd"] = generate(replace(GOTO, level="goto-distractor"), root / "gd.zarr", workers=1)
    w["goto_val"] = generate(replace(GOTO, split="val", episodes=20), root / "goto-val.zarr", workers=1)
    for i in range(2):
        w[f"shard{i}"] = generate(GOTO, root / f"shard-{i}", workers=1, shard=f"{i}/2")
    for name, args in (("il_run", IL), ("ivd_run", IVD), ("planner_run", PLANNER)):
        w[name] = root / name
        result = run_main([a.format(**w) for a in args])
        assert result.returncode == 0, result.stderr
    # A flipped value in `actions` (every chunk still decodes), and a frames chunk that does not decode.
    w["corrupt_actions"] = root / "corrupt-actions.zarr"
    shutil.copytree(w["goto"], w["corrupt_actions"])
    actions = zarr.open_group(str(w["corrupt_actions"]), mode="r+")["actions"]
    actions[0] = (int(actions[0]) + 1) % 3
    w["corrupt_frames"] = root / "corrupt-frames.zarr"
    shutil.copytree(w["goto"], w["corrupt_frames"])
    chunk = next(p for p in (w["corrupt_frames"] / "frames" / "c").rglob("*") if p.is_file())
    raw = bytearray(chunk.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    chunk.write_bytes(bytes(raw))
    for name in ("ds.zarr", "preset/goto/standard-train.zarr", "shard", "mix.zarr", "merged.zarr",
                 "examples.zarr", "il", "ivd", "planner", "finetune"):
        hold_lock(w["locked"] / name)
    return {k: str(v) for k, v in w.items()}


@dataclass(frozen=True)
class Case:
    args: list[str]
    needle: str
    code: int = 1          # 1: an error while running, 2: a bad command line
    env: dict | None = None


GENERATE = ["data", "generate", "--level", "goto", "--agent", "standard", "--episodes", "5", "--quiet"]
LOCKED = "being written by another ucap process (pid 1"
CASES = {
    # -- an output another process is writing: refused, naming the holder -------------------------
    "generate-locked": Case(GENERATE + ["--out", "{locked}/ds.zarr"], LOCKED),
    "preset-locked": Case(["data", "generate", "--preset", "demo", "--level", "goto", "--out", "{locked}/preset",
                           "--quiet"], LOCKED),
    "shard-locked": Case(GENERATE + ["--shard", "0/2", "--out", "{locked}/shard"], LOCKED),
    "mix-locked": Case(["data", "mix", "{goto}", "--out", "{locked}/mix.zarr"], LOCKED),
    "merge-locked": Case(["data", "merge", "{shard0}", "{shard1}", "--out", "{locked}/merged.zarr"], LOCKED),
    "examples-locked": Case(["data", "examples", "--level", "goto", "--out", "{locked}/examples.zarr"], LOCKED),
    "train-il-locked": Case(with_out(IL, "{locked}/il"), LOCKED),
    "train-ivd-locked": Case(with_out(IVD, "{locked}/ivd"), LOCKED),
    "train-planner-locked": Case(with_out(PLANNER, "{locked}/planner"), LOCKED),
    "finetune-locked": Case(["finetune", "il", "--from", "{il_run}", "--data", "{goto}", "--agent", "standard",
                             "--steps", "1", "--out", "{locked}/finetune", "--quiet"], LOCKED),
    # -- unbounded or impossible requests: refused before the work ------------------------------------
    "episodes-huge": Case(["data", "generate", "--level", "goto", "--agent", "standard", "--episodes",
                           "999999999999", "--out", "{out}", "--quiet"], "lower --episodes"),
    "episodes-huge-shard": Case(["data", "generate", "--level", "goto", "--agent", "standard", "--episodes",
                                 "999999999999", "--shard", "1/4", "--out", "{out}", "--quiet"], "lower --episodes"),
    "min-length-unreachable": Case(GENERATE + ["--min-length", "1000", "--out", "{out}"], "lower --min-length"),
    "min-length-unreachable-workers": Case(GENERATE + ["--episodes", "30", "--block-size", "10", "--workers", "2",
                                                       "--min-length", "1000", "--out", "{out}"],
                                           "lower --min-length"),
    "min-length-unreachable-shard": Case(GENERATE + ["--min-length", "1000", "--shard", "0/2", "--out", "{out}"],
                                         "lower --min-length"),
    "resume-steps-below-the-run": Case(IL + ["--resume", "--steps", "1"], "past --steps 1"),
    # -- settings that must not be silently accepted --------------------------------------------------
    "resume-il-lr": Case(IL + ["--resume", "--lr", "0.5"], "--lr 0.001"),
    "resume-il-data": Case(IL + ["--resume", "--data", "{gd}"], "--data"),
    "resume-il-val-data": Case(IL + ["--resume", "--val-data", "{goto_val}"], "--val-data"),
    "resume-il-precision": Case(IL + ["--resume", "--precision", "bf16"], "--precision fp32"),
    "resume-il-seed": Case(IL + ["--resume", "--seed", "3"], "--seed 0"),
    "resume-ivd-channels": Case(IVD + ["--resume", "--channels", "16"], "--channels 8"),
    "resume-ivd-lr": Case(IVD + ["--resume", "--lr", "0.5"], "--lr"),
    "resume-planner-batch-size": Case(PLANNER + ["--resume", "--batch-size", "4"], "--batch-size 8"),
    "resume-planner-ema": Case(PLANNER + ["--resume", "--ema", "0.5"], "--ema"),
    "resume-planner-codec": Case(PLANNER + ["--resume", "--codec", "raw"], "--codec"),
    "evaluate-policy-of-another-level": Case(["evaluate", "--level", "goto-distractor", "--policy", "{il_run}",
                                              "--episodes", "1", "--quiet"], "trained on goto, not goto-distractor"),
    "evaluate-ivd-of-another-level": Case(["evaluate", "--level", "goto-distractor", "--oracle-planner", "--ivd",
                                           "{ivd_run}", "--episodes", "1", "--quiet"], "trained on goto,"),
    "evaluate-planner-of-another-level": Case(["evaluate", "--level", "goto-distractor", "--planner",
                                               "{planner_run}", "--ivd", "{ivd_run}", "--episodes", "1", "--quiet"],
                                              "trained on goto,"),
    "render-policy-of-another-level": Case(["render", "--level", "goto-distractor", "--policy", "{il_run}", "--out",
                                            "{cases}/r.gif"], "trained on goto,"),
    "finetune-il-on-another-level": Case(["finetune", "il", "--from", "{il_run}", "--data", "{gd}", "--agent",
                                          "standard", "--steps", "1", "--out", "{out}", "--quiet"],
                                         "trained on goto"),
    "finetune-planner-on-another-level": Case(["finetune", "planner", "--from", "{planner_run}", "--data", "{gd}",
                                               "--agent", "standard", "--steps", "1", "--out", "{out}", "--quiet"],
                                              "trained on goto"),
    "ema-one": Case(with_out(IL) + ["--ema", "1"], "--ema", 2),
    "ema-two": Case(with_out(IL) + ["--ema", "2"], "--ema", 2),
    "lr-zero": Case(with_out(IL) + ["--lr", "0"], "--lr", 2),
    "lr-nan": Case(with_out(IL) + ["--lr", "nan"], "--lr", 2),
    "lr-inf": Case(with_out(IL) + ["--lr", "inf"], "--lr", 2),
    "max-minutes-zero": Case(with_out(IL) + ["--max-minutes", "0"], "--max-minutes", 2),
    "execute-past-the-plan": Case(["evaluate", "--level", "goto", "--expert", "--execute", "4"], "--execute", 2),
    "corrupted-actions": Case(with_out(IL) + ["--data", "{corrupt_actions}"], "checksum mismatch in actions"),
    "corrupted-frames": Case(with_out(IL) + ["--data", "{corrupt_frames}"], "checksum mismatch in frames"),
    # -- what used to end in a traceback: one line, exit 1 --------------------------------------------------
    "corrupted-frames-no-verify": Case(with_out(IL) + ["--data", "{corrupt_frames}", "--no-verify"],
                                       "array 'frames' cannot be read"),
    "generate-out-under-a-file": Case(GENERATE + ["--out", "{file}/x.zarr"], "is a file"),
    "preset-out-under-a-file": Case(["data", "generate", "--preset", "demo", "--level", "goto", "--out",
                                     "{file}/p", "--quiet"], "is a file"),
    "shard-out-under-a-file": Case(GENERATE + ["--shard", "0/2", "--out", "{file}/s"], "is a file"),
    "mix-out-under-a-file": Case(["data", "mix", "{goto}", "--out", "{file}/m.zarr"], "is a file"),
    "merge-out-under-a-file": Case(["data", "merge", "{shard0}", "{shard1}", "--out", "{file}/m.zarr"],
                                   "is a file"),
    "examples-out-under-a-file": Case(["data", "examples", "--level", "goto", "--out", "{file}/e.zarr"],
                                      "is a file"),
    "train-il-out-under-a-file": Case(with_out(IL, "{file}/run"), "is a file"),
    "train-il-out-is-a-file": Case(with_out(IL, "{file}"), "is a file, not a directory"),
    "train-ivd-out-under-a-file": Case(with_out(IVD, "{file}/run"), "is a file"),
    "train-planner-out-under-a-file": Case(with_out(PLANNER, "{file}/run"), "is a file"),
    "finetune-out-under-a-file": Case(["finetune", "il", "--from", "{il_run}", "--data", "{goto}", "--agent",
                                       "standard", "--steps", "1", "--out", "{file}/ft", "--quiet"], "is a file"),
    "evaluate-out-under-a-file": Case(["evaluate", "--level", "goto", "--expert", "--episodes", "1", "--out",
                                       "{file}/report.json", "--quiet"], "is a file"),
    "train-device-tpu": Case(with_out(IL) + ["--device", "tpu"], "use auto, cpu, cuda or cuda:N"),
    "train-device-cuda-7": Case(with_out(IL) + ["--device", "cuda:7"], "cuda"),
    "evaluate-device-tpu": Case(["evaluate", "--level", "goto", "--planner", "{planner_run}", "--ivd", "{ivd_run}",
                                 "--device", "tpu", "--episodes", "1", "--quiet"], "use auto, cpu, cuda or cuda:N"),
    "cache-dir-unwritable": Case(with_out(IL), "UCAP_CACHE_DIR", env={"UCAP_CACHE_DIR": "{file}/cache"}),
    "sample-out-not-png": Case(["sample", "--planner", "{missing}", "--out", "{cases}/plan.txt"], "PNG"),
    "render-out-not-gif": Case(["render", "--level", "goto", "--expert", "--out", "{cases}/episode.png"], "GIF"),
    "sample-out-under-a-file": Case(["sample", "--planner", "{planner_run}", "--out", "{file}/plan.png"],
                                    "is a file"),
}


def outcome(result, case: Case) -> str:
    """``clear`` (one ``ucap: error:`` line with the needle and the right status), ``traceback``, ``silent``
    (exit 0) or ``unclear``."""
    lines = result.stderr.strip().splitlines()
    if "Traceback" in result.stderr:
        return "traceback"
    if result.returncode == 0:
        return "silent"
    if (len(lines) == 1 and lines[0].startswith("ucap: error:") and case.needle in lines[0]
            and result.returncode == case.code == error_exit_code(lines[0])):
        return "clear"
    return "unclear"


def run_case(name: str, world: dict, monkeypatch) -> tuple:
    case = CASES[name]
    fill = {**world, "out": str(Path(world["cases"]) / name)}
    for key, value in (case.env or {}).items():
        monkeypatch.setenv(key, value.format(**fill))
    result = run_main([a.format(**fill) for a in case.args])
    return result, Path(fill["out"])


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("bad-inputs")
    world = build_world(root)
    Path(world["cases"]).mkdir()
    return world


@pytest.mark.parametrize("name", CASES)
def test_bad_input_is_one_clear_line_and_leaves_nothing(name, world, monkeypatch):
    result, out = run_case(name, world, monkeypatch)
    assert outcome(result, CASES[name]) == "clear", (result.returncode, result.stderr[-3000:])
    assert result.stdout == ""
    for leftover in (out, *(out.with_name(out.name + s) for s in (".parts", ".tmp", ".lock"))):
        assert not leftover.exists(), leftover
    locked = Path(world["locked"])
    assert all(json.loads(p.read_text())["pid"] == 1 for p in locked.rglob("*.lock"))  # never taken from a live pid


# --- the same checks for library calls -------------------------------------------------------------------

def _il(world, tmp_path, **changes):
    base = {"data": world["goto"], "out": str(tmp_path / "run"), "steps": 2, "batch_size": 16, "channels": 8,
            "encoder": "hash", "precision": "fp32"}
    return ILTrainConfig(**{**base, **changes})


LIBRARY = {
    "ema-two": (lambda w, t: train_il(_il(w, t, ema=2.0), progress=False), "ema must be < 1"),
    "ema-one": (lambda w, t: train_il(_il(w, t, ema=1.0), progress=False), "ema must be < 1"),
    "lr-nan": (lambda w, t: train_il(_il(w, t, lr=math.nan), progress=False), "lr must be a finite number"),
    "lr-negative": (lambda w, t: train_il(_il(w, t, lr=-1e-3), progress=False), "lr must be > 0"),
    "max-minutes-zero": (lambda w, t: train_il(_il(w, t, max_minutes=0.0), progress=False), "max_minutes must be > 0"),
    "steps-zero-ivd": (lambda w, t: train_ivd(IVDTrainConfig(data=w["goto"], out=str(t / "ivd"), steps=0), "standard",
                                              progress=False), "steps must be >= 1"),
    "device-tpu-planner": (lambda w, t: train_planner(apply_preset(TrainConfig(
        data=w["goto"], out=str(t / "p"), preset="tiny", encoder="hash", device="tpu"), {"preset", "device"}),
        progress=False), "unknown device 'tpu'"),
    "execute-past-the-plan": (lambda w, t: InferenceConfig(execute=4), "execute must be <= 3"),
    "policy-of-another-level": (lambda w, t: build_method("goto-distractor", policy=w["il_run"]), "trained on goto"),
    "episodes-huge": (lambda w, t: generate(replace(GOTO, episodes=10 ** 12), t / "huge.zarr"), "lower --episodes"),
}


@pytest.mark.parametrize("name", LIBRARY)
def test_library_calls_are_checked_as_the_cli_is(name, world, tmp_path):
    call, needle = LIBRARY[name]
    with pytest.raises(UcapError, match=needle.replace("(", r"\(")):
        call(world, tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_the_memory_check_counts_the_blocks_in_flight(tmp_path, monkeypatch):
    monkeypatch.setattr(importlib.import_module("ucap.data.generate"), "_available_memory", lambda: 1.5e9)
    config = GenerationConfig("goto", "standard", 2_000_000, block_size=1_000_000)
    check_resources(config, tmp_path / "a.zarr", workers=1)  # one block of at least 0.98 GB: fits
    with pytest.raises(UcapError, match="memory.*--workers"):
        check_resources(config, tmp_path / "a.zarr", workers=2)


# --- no silent acceptance beyond the command line -----------------------------------------------------

def test_swapped_block_files_are_redone_not_reused(world, tmp_path):
    """A block file under another block's name (swapped, copied) is detected by its index and redone, so the
    dataset is the one a clean run makes."""
    parts = tmp_path / "swapped.zarr.parts"
    run_blocks(GOTO, parts, [0, 1], workers=1)
    a, b = block_path(parts, 0), block_path(parts, 1)
    a.rename(tmp_path / "0.npz")
    b.rename(a)
    (tmp_path / "0.npz").rename(b)
    assert Block.load(a, GOTO.block_fingerprint(), 0) is None
    ds = open_dataset(generate(GOTO, tmp_path / "swapped.zarr", workers=1))
    assert ds.content_hash == open_dataset(world["goto"]).content_hash


def test_an_unexpected_file_system_error_is_one_line(monkeypatch, world):
    import ucap.data.store

    def denied(path):
        raise PermissionError(13, "Permission denied", str(path))

    monkeypatch.setattr(ucap.data.store, "open_dataset", denied)
    result = run_main(["data", "info", world["goto"]])
    assert result.returncode == 1 and result.stderr == f"ucap: error: Permission denied: {world['goto']}\n"


def test_evaluate_checks_its_out_before_evaluating(monkeypatch, world):
    import ucap.evaluate

    monkeypatch.setattr(ucap.evaluate, "evaluate", lambda *a, **k: pytest.fail("evaluated before checking --out"))
    result = run_main(["evaluate", "--level", "goto", "--expert", "--out", f"{world['file']}/r.json", "--quiet"])
    assert result.returncode == 1 and "is a file" in result.stderr


# --- leftovers and logs -------------------------------------------------------------------------------

def _planner(world, out, **changes):
    base = {"data": world["goto"], "out": str(out), "preset": "tiny", "steps": 4, "batch_size": 8, "encoder": "hash",
            "precision": "fp32", "val_batches": 1, "log_every": 1, "val_every": 2, "ckpt_every": 2, "warmup": 0}
    base.update(changes)
    return apply_preset(TrainConfig(**base), set(base))


def test_a_nan_stop_leaves_no_run_directory(world, tmp_path):
    out = tmp_path / "nan"
    with pytest.raises(UcapError, match="loss became"):
        train_planner(_planner(world, out, lr=1e30, grad_clip=0.0, ckpt_every=100, val_every=100), progress=False)
    assert list(tmp_path.iterdir()) == []  # no config.json, log.jsonl, tb/ or lock


def _logged_steps(out: Path) -> list[int]:
    return [json.loads(line)["step"] for line in (out / "log.jsonl").read_text().splitlines()
            if "loss" in json.loads(line)]


def test_a_resumed_run_logs_each_step_once_and_keeps_its_first_config(world, tmp_path, monkeypatch):
    import ucap.training

    out = tmp_path / "run"
    log = ucap.training.Logger.log

    def interrupted_after_step_3(self, record):  # the log is one step ahead of the checkpoint at step 2
        log(self, record)
        if record["step"] == 3:
            raise KeyboardInterrupt

    monkeypatch.setattr(ucap.training.Logger, "log", interrupted_after_step_3)
    with pytest.raises(KeyboardInterrupt):
        train_il(_il(world, tmp_path, steps=4, log_every=1, ckpt_every=2, val_every=2), progress=False)
    monkeypatch.undo()
    assert _logged_steps(out) == [1, 2, 3] and load_checkpoint(out / "last.pt", "ucap-il")["step"] == 2
    train_il(_il(world, tmp_path, steps=6, log_every=1, ckpt_every=2, val_every=2), resume=True, progress=False)
    assert _logged_steps(out) == [1, 2, 3, 4, 5, 6]
    config = json.loads((out / "config.json").read_text())
    assert config["train"]["steps"] == 4 and config["resumed"][0]["step"] == 2
    assert config["resumed"][0]["train"] == {"steps": 6}


def test_max_minutes_counts_per_call_and_a_resume_extends_it(world, tmp_path):
    out = train_il(_il(world, tmp_path, steps=5, max_minutes=1e-9), progress=False)
    assert load_checkpoint(out / "last.pt", "ucap-il")["step"] == 1
    train_il(_il(world, tmp_path, steps=5, max_minutes=60.0), resume=True, progress=False)
    assert load_checkpoint(out / "last.pt", "ucap-il")["step"] == 5


def test_the_progress_bar_shows_the_logged_loss(world, tmp_path, capsys):
    """After a validation the bar used to show loss=nan (the mean of the losses the log step had just
    emptied); it shows the loss of the last log line."""
    out = train_il(_il(world, tmp_path, steps=4, log_every=2, val_every=2, ckpt_every=2), progress=True)
    bar = capsys.readouterr().err
    assert "nan" not in bar
    last = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert f"loss={last[-2]['loss']:.4f}" in bar.splitlines()[-1] and f"val_loss={last[-1]['val_loss']:.4f}" in bar


def test_a_resume_refuses_weights_of_a_dataset_moved_and_changed(world, tmp_path):
    """Datasets are compared by content: a moved copy resumes, other content with the same path does not."""
    moved = tmp_path / "moved.zarr"
    shutil.copytree(world["goto"], moved)
    run = Path(world["il_run"])
    copy = tmp_path / "il"
    shutil.copytree(run, copy)
    saved = json.loads(load_checkpoint(copy / "last.pt", "ucap-il")["train_config"])
    config = ILTrainConfig(**{**saved, "data": str(moved), "out": str(copy), "steps": 3})
    train_il(config, resume=True, progress=False)
    assert load_checkpoint(copy / "last.pt", "ucap-il")["step"] == 3
    shutil.rmtree(moved)
    shutil.copytree(world["gd"], moved)
    with pytest.raises(UcapError, match="not the dataset"):
        train_il(replace(config, steps=4), resume=True, progress=False)
    assert load_checkpoint(copy / "last.pt", "ucap-il")["step"] == 3


def test_a_bad_ray_address_is_one_line(tmp_path):
    """In a process of its own: ray.init installs signal handlers in the process that calls it, which
    forked data-generation workers of a later test would inherit."""
    pytest.importorskip("ray")
    result = subprocess.run([sys.executable, "-m", "ucap.cli", "reproduce", "table1", "--preset", "demo", "--out",
                             str(tmp_path / "out"), "--ray", "bogus://x"], capture_output=True, text=True,
                            timeout=300)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "cannot connect to a Ray cluster" in lines[0], result.stderr[-2000:]
    assert result.returncode == error_exit_code(lines[0]) == 1
