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

import numpy as np
import pytest
import torch
import zarr
from conftest import error_exit_code, run_main

from ucap.act.methods import InferenceConfig, build_method
from ucap.core.errors import UcapError
from ucap.core.locks import lock_path
from ucap.core.runtime import load_checkpoint
from ucap.data.generate import Block, GenerationConfig, block_path, check_resources, generate, run_blocks
from ucap.data.store import open_dataset
from ucap.train.il import ILTrainConfig, train_il
from ucap.train.ivd import IVDTrainConfig, train_ivd
from ucap.train.planner import TrainConfig, apply_preset, train_planner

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
    damage_world(root, w)
    for name in ("ds.zarr", "preset/goto/standard-train.zarr", "shard", "mix.zarr", "merged.zarr",
                 "examples.zarr", "il", "ivd", "planner", "finetune"):
        hold_lock(w["locked"] / name)
    return {k: str(v) for k, v in w.items()}


def edit_attrs(path: Path, change) -> None:
    """``change(attributes)`` applied to a dataset's zarr.json in place (as a hand edit would)."""
    meta = json.loads((path / "zarr.json").read_text())
    change(meta["attributes"])
    (path / "zarr.json").write_text(json.dumps(meta))


def damage_world(root: Path, w: dict) -> None:
    """Damaged datasets, checkpoints and runs: what verified loading and the run directory check refuse."""
    def copy(name, source):
        w[name] = root / name
        shutil.copytree(w[source], w[name])
        return w[name]

    # an action changed and the checksum table emptied, as if no checksum had ever been written
    zarr.open_group(str(copy("emptied", "goto")), mode="r+")["actions"][0] = 2
    edit_attrs(w["emptied"], lambda a: (a.update(checksums={}), a.pop("attrs_sha256", None)))
    edit_attrs(copy("relevelled", "goto"), lambda a: a.update(level="goto-distractor"))
    edit_attrs(copy("no_level", "goto"), lambda a: (a.pop("level"), a.pop("attrs_sha256", None)))
    edit_attrs(copy("bad_grid", "goto"), lambda a: (a.update(grid="8x8"), a.pop("attrs_sha256", None)))
    ckpt = torch.load(copy("flipped_il", "il_run") / "best.pt", weights_only=True)
    first = next(iter(ckpt["ema"]))
    ckpt["ema"][first] = -ckpt["ema"][first]  # weights changed, the saved checksum kept
    torch.save(ckpt, w["flipped_il"] / "best.pt")
    ckpt = torch.load(copy("flipped_planner", "planner_run") / "best.pt", weights_only=True)
    first = next(iter(ckpt["ema"]))
    ckpt["ema"][first] = -ckpt["ema"][first]
    torch.save(ckpt, w["flipped_planner"] / "best.pt")
    (copy("kept_il", "il_run") / "last.pt").unlink()  # kept as the pretrained bundle is: best.pt + config.json
    (copy("bad_config_il", "il_run") / "config.json").write_text("{not json")
    w["user_dir"] = root / "user-dir"
    w["user_dir"].mkdir()
    (w["user_dir"] / "config.json").write_text('{"mine": true}')
    (w["user_dir"] / "mine.gif").write_text("not a picture")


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
    # -- never write over what the user has -------------------------------------------------------------
    "train-il-into-user-files": Case(with_out(IL, "{user_dir}"), "holds no ucap-il run"),
    "train-il-resume-into-user-files": Case(with_out(IL, "{user_dir}") + ["--resume"], "holds no ucap-il run"),
    "train-il-over-a-kept-model": Case(with_out(IL, "{kept_il}"), "holds a kept model"),
    "train-il-resume-a-kept-model": Case(with_out(IL, "{kept_il}") + ["--resume"], "holds a kept model"),
    "train-ivd-over-a-kept-model": Case(with_out(IVD, "{kept_il}"), "holds a kept model"),
    "train-planner-into-user-files": Case(with_out(PLANNER, "{user_dir}"), "holds no ucap-planner run"),
    "train-il-out-inside-data": Case(with_out(IL, "{goto}/run"), "is inside the dataset"),
    "train-il-out-is-data": Case(with_out(IL, "{goto}"), "is inside --data"),
    "train-il-out-inside-val-data": Case(with_out(IL, "{goto_val}/run") + ["--val-data", "{goto_val}"],
                                         "is inside the dataset"),
    "finetune-into-user-files": Case(["finetune", "il", "--from", "{il_run}", "--data", "{goto}", "--agent",
                                      "standard", "--steps", "1", "--out", "{user_dir}", "--quiet"],
                                     "holds no ucap-il run"),
    "resume-with-an-unreadable-config": Case(with_out(IL, "{bad_config_il}") + ["--resume"], "cannot be read"),
    "evaluate-out-exists": Case(["evaluate", "--level", "goto", "--expert", "--episodes", "1", "--out",
                                 "{user_dir}/config.json", "--quiet"], "exists; pass --force"),
    "evaluate-force-over-a-users-file": Case(["evaluate", "--level", "goto", "--expert", "--episodes", "1", "--out",
                                              "{user_dir}/config.json", "--force", "--quiet"],
                                             "is not a ucap evaluation report"),
    "render-over-a-users-file": Case(["render", "--level", "goto", "--expert", "--out", "{user_dir}/mine.gif"],
                                      "exists; pass --force"),
    "render-force-over-a-users-file": Case(["render", "--level", "goto", "--expert", "--out", "{user_dir}/mine.gif",
                                            "--force"], "is not a GIF image"),
    "evaluate-out-is-a-directory": Case(["evaluate", "--level", "goto", "--expert", "--episodes", "1", "--out",
                                         "{user_dir}", "--quiet"], "is a directory; name a file"),
    "reproduce-into-user-files": Case(["reproduce", "table1", "--preset", "demo", "--out", "{user_dir}"],
                                      "not a ucap reproduce directory"),
    # -- what is loaded is what was saved -------------------------------------------------------------
    "checkpoint-flipped-by-path": Case(["evaluate", "--level", "goto", "--policy", "{flipped_il}", "--episodes",
                                        "1", "--quiet"], "do not match the checksum saved with them"),
    # learned dynamics, no --dynamics-model: its model is learned first; the error must still be the one line
    "evaluate-a-flipped-planner": Case(["evaluate", "--level", "goto", "--planner", "{flipped_planner}", "--ivd",
                                        "{ivd_run}", "--episodes", "1", "--quiet"], "do not match the checksum"),
    "finetune-from-a-flipped-checkpoint": Case(["finetune", "il", "--from", "{flipped_il}", "--data", "{goto}",
                                                "--agent", "standard", "--steps", "1", "--out", "{out}", "--quiet"],
                                               "do not match the checksum"),
    "dataset-checksum-table-emptied": Case(with_out(IL) + ["--data", "{emptied}"], "(attrs_sha256) is missing"),
    "dataset-level-edited": Case(with_out(IL) + ["--data", "{relevelled}"], "attributes (zarr.json) do not match"),
    "dataset-level-edited-info": Case(["data", "info", "{relevelled}"], "attributes (zarr.json) do not match"),
    "dataset-level-missing": Case(["data", "info", "{no_level}"], "attribute 'level' is missing"),
    "dataset-grid-ill-typed": Case(with_out(IL) + ["--data", "{bad_grid}"], "attribute 'grid'"),
    # -- bounded requests, the limit in the error -------------------------------------------------------
    "evaluate-episodes-huge": Case(["evaluate", "--level", "goto", "--expert", "--episodes", "999999999999"],
                                   "<= 100000", 2),
    "candidates-huge": Case(["evaluate", "--level", "goto", "--planner", "{planner_run}", "--ivd", "{ivd_run}",
                             "--candidates", "100000"], "<= 64", 2),
    "sample-nfe-huge": Case(["sample", "--planner", "{planner_run}", "--nfe", "99999999", "--out",
                             "{cases}/p.png"], "<= 1000", 2),
    "batch-size-huge": Case(with_out(IL) + ["--batch-size", "100000000"], "<= 65536", 2),
    "workers-huge": Case(GENERATE + ["--workers", "100000", "--out", "{out}"], "<= 512", 2),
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
    assert sorted(p.name for p in Path(world["user_dir"]).iterdir()) == ["config.json", "mine.gif"]
    assert json.loads((Path(world["user_dir"]) / "config.json").read_text()) == {"mine": True}
    assert sorted(p.name for p in Path(world["kept_il"]).iterdir()) == sorted(
        p.name for p in Path(world["il_run"]).iterdir() if p.name != "last.pt")
    assert (Path(world["bad_config_il"]) / "config.json").read_text() == "{not json"
    assert not list(Path(world["goto"]).glob("run")) and not Path(world["user_dir"] + ".tmp").exists()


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
    import ucap.eval.evaluate

    monkeypatch.setattr(ucap.eval.evaluate, "evaluate", lambda *a, **k: pytest.fail("evaluated before checking --out"))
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

    out = tmp_path / "run"
    import ucap.train.loop

    log = ucap.train.loop.Logger.log

    def interrupted_after_step_3(self, record):  # the log is one step ahead of the checkpoint at step 2
        log(self, record)
        if record["step"] == 3:
            raise KeyboardInterrupt

    monkeypatch.setattr(ucap.train.loop.Logger, "log", interrupted_after_step_3)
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


# --- no writer replaces what the user has: pre-populated outputs, random files ------------------------

#: Each writer's command line, writing to ``{target}`` (a directory of the user's) or a file in it, and the
#: names of its own outputs that the user's directory holds too.
WRITERS = {
    "train-il": (with_out(IL, "{target}"), ["config.json", "log.jsonl", "best.pt"]),
    "train-il-out-dot": (with_out(IL, "."), ["config.json", "best.pt"]),
    "train-ivd": (with_out(IVD, "{target}"), ["config.json", "best.pt"]),
    "train-planner": (with_out(PLANNER, "{target}"), ["log.jsonl", "best.pt"]),
    "finetune": (["finetune", "il", "--from", "{il_run}", "--data", "{goto}", "--agent", "standard", "--steps", "1",
                  "--out", "{target}", "--quiet"], ["config.json"]),
    "data-generate": (GENERATE + ["--out", "{target}"], ["zarr.json"]),
    "data-mix": (["data", "mix", "{goto}", "--out", "{target}"], ["zarr.json"]),
    "data-merge": (["data", "merge", "{shard0}", "{shard1}", "--out", "{target}"], ["zarr.json"]),
    "data-examples": (["data", "examples", "--level", "goto", "--out", "{target}"], ["zarr.json"]),
    "evaluate": (["evaluate", "--level", "goto", "--expert", "--episodes", "1", "--out", "{target}/report.json",
                  "--force", "--quiet"], ["report.json"]),
    "render": (["render", "--level", "goto", "--expert", "--out", "{target}/episode.gif", "--force"], ["episode.gif"]),
    "sample": (["sample", "--planner", "{planner_run}", "--out", "{target}/plan.png", "--force"], ["plan.png"]),
    "reproduce": (["reproduce", "table1", "--preset", "demo", "--out", "{target}"], ["table1-config.json"]),
}
POOL = ("config.json", "log.jsonl", "best.pt", "last.txt", "notes.md", "zarr.json", "report.json", "tb/events",
        "data/0.bin", "results.csv")


def snapshot(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("seed", range(2))
@pytest.mark.parametrize("writer", WRITERS)
def test_no_writer_replaces_the_users_files(writer, seed, world, tmp_path, monkeypatch):
    """Every writer, pointed at a directory of the user's (random files, some with the writer's own names),
    refuses with one line and leaves every file as it was, with nothing beside it."""
    args, own = WRITERS[writer]
    rng = np.random.default_rng([seed, *writer.encode()])
    target = tmp_path / "mine"
    for name in {*own, *rng.choice(POOL, size=int(rng.integers(1, 5)), replace=False)}:
        (target / name).parent.mkdir(parents=True, exist_ok=True)
        (target / name).write_bytes(rng.bytes(int(rng.integers(0, 300))))
    before = snapshot(target)
    if writer == "train-il-out-dot":
        monkeypatch.chdir(target)
    result = run_main([a.format(**world, target=target) for a in args])
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 1 and len(lines) == 1 and lines[0].startswith("ucap: error:"), result.stderr[-2000:]
    assert snapshot(target) == before
    assert [p.name for p in tmp_path.iterdir()] == ["mine"]  # no lock, .tmp or .parts beside it


def test_evaluate_out_a_directory_names_it_and_leaves_no_tmp(world, tmp_path):
    result = run_main(["evaluate", "--level", "goto", "--expert", "--episodes", "1", "--out", tmp_path, "--quiet"])
    assert result.returncode == 1 and f"--out {tmp_path} is a directory" in result.stderr
    assert list(tmp_path.iterdir()) == [] and not list(tmp_path.parent.glob(f"{tmp_path.name}*.tmp"))


def test_force_replaces_the_commands_own_output(world, tmp_path):
    report = tmp_path / "report.json"
    args = ["evaluate", "--level", "goto", "--expert", "--episodes", "1", "--out", report, "--quiet"]
    assert run_main(args).returncode == 0
    assert run_main(args).returncode == 1  # exists: refused without --force
    assert run_main([*args, "--force"]).returncode == 0 and json.loads(report.read_text())["level"] == "goto"


# --- verified loading ------------------------------------------------------------------------------------

def test_every_load_path_checks_the_tensors(world):
    with pytest.raises(UcapError, match="do not match the checksum saved with them"):
        load_checkpoint(Path(world["flipped_il"]) / "best.pt", "ucap-il")
    with pytest.raises(UcapError, match="do not match the checksum"):
        build_method("goto", policy=world["flipped_il"])


def test_a_checkpoint_from_before_checksums_loads_with_one_note(world, tmp_path, capsys):
    ckpt = torch.load(Path(world["il_run"]) / "best.pt", weights_only=True)
    for key in ("tensor_sha256", "sha256", "sealed"):  # as written before checksums
        ckpt.pop(key)
    torch.save(ckpt, tmp_path / "old.pt")
    for _ in range(2):
        load_checkpoint(tmp_path / "old.pt", "ucap-il")
    assert capsys.readouterr().err.count("predates tensor checksums") == 1


@pytest.mark.parametrize("text,needle", [("{", "cannot be read"), ('{"files": {"planner/best.pt": 1}}', "damaged"),
                                         ('["files"]', "damaged")])
def test_a_damaged_pretrained_manifest_is_one_line(tmp_path, monkeypatch, text, needle):
    import ucap.core.pretrained

    (tmp_path / "set").mkdir()
    (tmp_path / "set" / "manifest.json").write_text(text)
    monkeypatch.setattr(ucap.core.pretrained, "ROOT", tmp_path)
    with pytest.raises(UcapError, match=needle):
        ucap.core.pretrained.resolve("pretrained:set", "planner")


def test_an_unfinished_ivd_is_named_when_used(world, tmp_path, capsys):
    out = train_ivd(IVDTrainConfig(data=world["goto"], out=str(tmp_path / "ivd"), steps=40, batch_size=16,
                                   channels=8, precision="fp32", max_minutes=1e-9), "standard", progress=False)
    capsys.readouterr()
    build_method("goto", oracle_planner=True, ivd=str(out))
    assert "is unfinished (step 1 of 40)" in capsys.readouterr().err


# --- the Python API checks what it is given ------------------------------------------------------------------

def _observation(level: str = "goto", seed: int = 1) -> dict:
    from ucap.world.envs import make_env

    return make_env(level).reset(seed=seed)[0]


def _absent_object(obs: dict) -> str:
    """A GoTo instruction naming no object of ``obs``'s grid."""
    from ucap.act.agent import MISSION

    return next(m for m in (f"go to the {c} {t}" for c in ("red", "green", "blue", "purple", "yellow", "grey")
                            for t in ("ball", "box", "key")) if MISSION.fullmatch(m) and m != obs["mission"]
                and not _names_object(obs, m))


def _names_object(obs: dict, mission: str) -> bool:
    from minigrid.core.constants import COLOR_TO_IDX, OBJECT_TO_IDX

    colour, kind = mission.split()[-2:]
    image = obs["image"]
    return bool(((image[..., 0] == OBJECT_TO_IDX[kind]) & (image[..., 1] == COLOR_TO_IDX[colour])).any())


def _with_code(obs: dict, value: int) -> dict:
    image = obs["image"].copy()
    image[0, 0, 0] = value
    return {**obs, "image": image}


BAD_OBSERVATIONS = {
    "not-a-dict": (lambda o: o["image"], "a dict with image, direction and mission"),
    "missing-key": (lambda o: {k: v for k, v in o.items() if k != "direction"}, "a dict with image"),
    "wrong-dtype": (lambda o: {**o, "image": o["image"].astype(np.float32)}, "uint8 array"),
    "wrong-rank": (lambda o: {**o, "image": o["image"][..., 0]}, r"\(width, height, 3\)"),
    "direction-out-of-range": (lambda o: {**o, "direction": 4}, "int 0-3"),
    "direction-not-the-agents": (lambda o: {**o, "direction": (o["direction"] + 1) % 4}, "not the direction"),
    "object-code-out-of-range": (lambda o: _with_code(o, 200), "object code 200"),
    "another-grid": (lambda o: _observation("goto-distractor-large"), "19x19, but goto is 8x8"),
    "mission-outside-the-language": (lambda o: {**o, "mission": "pick up the red ball"}, "GoTo instruction"),
    "mission-naming-no-object": (lambda o: {**o, "mission": _absent_object(o)}, "names no object of the grid"),
}


@pytest.fixture(scope="module")
def api_agent(world):
    from ucap.act.agent import load_agent

    return load_agent(policy=world["il_run"], embodiment="standard")


@pytest.mark.parametrize("name", BAD_OBSERVATIONS)
def test_act_refuses_a_malformed_observation(name, api_agent):
    change, needle = BAD_OBSERVATIONS[name]
    with pytest.raises(UcapError, match=needle):
        api_agent.act(change(_observation()))


def test_act_takes_the_levels_observations(api_agent):
    assert 0 <= api_agent.act(_observation()) < 19


def test_act_takes_more_distractors_on_the_same_grid(api_agent):
    """A goto policy on goto-distractor's layouts (3 more objects): the model's business, not an error."""
    assert 0 <= api_agent.act(_observation("goto-distractor")) < 19
