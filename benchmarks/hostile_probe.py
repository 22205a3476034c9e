"""Hostile probe (issue 55): what a new user would try, counted per class and outcome. Not a test: it prints a
table, and the cases that did not end as they should, so that a regression is seen as a count.

    PYTHONPATH=src python benchmarks/hostile_probe.py [--only CLASS,...] [--list]

Each case is a command line (run through ``ucap.cli.main`` in this process, with an alarm for hangs), a library
call, or a process signalled from outside (SIGTERM, Ctrl-C, kill -9). Every case runs in one shared world (a goto
dataset and its splits, shards, a trained IL, IVD, planner and dynamics model, a report), snapshotted before
and after: a file of the world changed is data loss, a path left by a refused command a leftover. Outcomes:
clear error (one ``ucap: error:`` line, exit 1 or 2), valid and fine (a valid request that ran), silent or wrong
(a mistake accepted, a valid request refused, or an unclear message), traceback, leftover, hang, data loss.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import io
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import traceback
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

OUTCOMES = ["clear error", "valid and fine", "silent or wrong", "traceback", "leftover", "hang", "data loss"]
PY = sys.executable
SRC = str(Path(__file__).resolve().parents[1] / "src")
IL = ["train", "il", "--steps", "2", "--batch-size", "16", "--channels", "8", "--val-every", "2", "--ckpt-every",
      "2", "--encoder", "hash", "--precision", "fp32", "--quiet"]
IVD = ["train", "ivd", "--agent", "standard", "--steps", "2", "--batch-size", "16", "--channels", "8",
       "--val-every", "2", "--ckpt-every", "2", "--precision", "fp32", "--quiet"]
PLANNER = ["train", "planner", "--preset", "tiny", "--steps", "2", "--batch-size", "8", "--val-batches", "1",
           "--val-every", "2", "--ckpt-every", "2", "--encoder", "hash", "--precision", "fp32", "--quiet"]
GEN = ["data", "generate", "--level", "goto", "--agent", "standard", "--episodes", "5", "--quiet"]
EVAL = ["evaluate", "--level", "goto", "--episodes", "1", "--quiet"]
LOCKED = "being written by another ucap process"


@dataclass
class Case:
    cls: str
    name: str
    run: list | Callable            # a command line (templated with the world) or a call taking the world
    ok: bool = False                # a valid request: it must run (exit 0)
    needle: str = ""                # for an error: words its one line must hold
    setup: Callable | None = None   # makes the case's own inputs (in its directory): returns names for templates
    env: dict = field(default_factory=dict)
    timeout: int = 120
    passed: str = "valid and fine"  # the outcome of a call that raised nothing (a signal case: one clear line)


class Hang(BaseException):
    pass


def _alarm(signum, frame):
    raise Hang


# --- running --------------------------------------------------------------------------------------

@dataclass
class Result:
    code: object
    err: str
    traceback: str = ""
    hang: bool = False
    left: str = ""  # processes, locks or temporary files a signalled command left


def run_cli(args: list[str], timeout: int) -> Result:
    from ucap.cli import main

    out, err = io.StringIO(), io.StringIO()
    previous = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(timeout)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main([str(a) for a in args])
            except SystemExit as exit_:
                code = exit_.code
        return Result(code, err.getvalue())
    except Hang:
        return Result(None, err.getvalue(), hang=True)
    except BaseException:
        return Result(None, err.getvalue(), traceback=traceback.format_exc())
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def run_call(call: Callable, w: dict, timeout: int) -> Result:
    from ucap.core.errors import UcapError

    err = io.StringIO()
    previous = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(timeout)
    try:
        with contextlib.redirect_stderr(err):
            call(w)
        return Result(0, err.getvalue())
    except UcapError as error:
        return Result(1, err.getvalue() + f"ucap: error: {error}\n")
    except Hang:
        return Result(None, err.getvalue(), hang=True)
    except BaseException:
        return Result(None, err.getvalue(), traceback=traceback.format_exc())
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def ucap_process(args: list[str], **kwargs) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": SRC + os.pathsep + os.environ.get("PYTHONPATH", "")}
    return subprocess.Popen([PY, "-m", "ucap", *map(str, args)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True, start_new_session=True, env=env, preexec_fn=_as_in_a_terminal, **kwargs)


def _as_in_a_terminal() -> None:
    """Ctrl-C handled as in a terminal even where this probe runs as a background job (SIGINT ignored, which a
    child inherits: Python then installs no KeyboardInterrupt)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def signalled(args: list[str], sig: int, when: Callable[[], bool] | float, out: Path, code: int,
              line: str) -> Callable:
    """A case: ``ucap ARGS`` signalled with ``sig`` (SIGINT to its whole group, as Ctrl-C) once ``when``; it
    must end within 60 s with exit ``code`` and the one line ``line``, leaving no process, lock or .tmp."""
    def call(w):
        from ucap.core.errors import UcapError

        proc = ucap_process([a.format(**w) if isinstance(a, str) else a for a in args])
        deadline = time.time() + 180
        if callable(when):
            while not when() and proc.poll() is None and time.time() < deadline:
                time.sleep(0.2)
        else:
            time.sleep(when)
        if proc.poll() is not None:
            raise UcapError(f"ended before the signal (exit {proc.returncode}): {proc.stderr.read()[-300:]}")
        if sig == signal.SIGINT:
            os.killpg(proc.pid, sig)
        else:
            proc.send_signal(sig)
        try:
            _, err = proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            raise Hang from None
        time.sleep(2)  # what the process left: workers still running in its group
        group = subprocess.run(["ps", "-o", "pid=,cmd=", "-g", str(proc.pid)], capture_output=True, text=True).stdout
        stale = [str(p) for p in Path(out.format(**w) if isinstance(out, str) else out).parent.rglob("*")
                 if p.name.endswith((".lock", ".tmp"))]
        if group.strip() or stale:
            raise Leftover(f"left {group.strip()[:200]} {stale}")
        lines = err.strip().splitlines()
        if "Traceback" in err:
            raise RuntimeError(err)
        if proc.returncode != code or lines != [line]:
            raise Unclear(f"exit {proc.returncode}, stderr {err.strip()[-400:]!r}")
    return call


class Leftover(Exception):
    pass


class Unclear(Exception):
    pass


# --- the world ------------------------------------------------------------------------------------

def build_world(root: Path) -> dict:
    from dataclasses import replace

    from ucap.cli import main
    from ucap.data.generate import GenerationConfig, generate
    from ucap.eval.evaluate import __name__ as _  # noqa: F401  (imported once, before the timing of the cases)

    goto = GenerationConfig("goto", "standard", 40, block_size=20)
    w = {"root": str(root), "cases": str(root / "cases")}
    (root / "cases").mkdir()
    w["goto"] = str(generate(goto, root / "goto.zarr", workers=1))
    w["test"] = str(generate(replace(goto, split="test", episodes=10, block_size=10), root / "test.zarr", workers=1))
    w["val"] = str(generate(replace(goto, split="val", episodes=10, block_size=10), root / "val.zarr", workers=1))
    w["gd"] = str(generate(replace(goto, level="goto-distractor", episodes=20, block_size=10), root / "gd.zarr",
                           workers=1))
    w["wsad"] = str(generate(replace(goto, agent="wsad", episodes=20, block_size=10), root / "wsad.zarr", workers=1))
    for i in range(2):
        w[f"shard{i}"] = str(generate(goto, root / f"shard-{i}", workers=1, shard=f"{i}/2"))
    for name, args in (("il", IL), ("ivd", IVD), ("planner", PLANNER)):
        w[name] = str(root / name)
        with contextlib.redirect_stderr(io.StringIO()):
            assert main([*args, "--data", w["goto"], "--out", w[name]]) == 0, name
    w["dyn"] = str(root / "dyn")
    assert main(["train", "dynamics", "--data", w["goto"], "--out", w["dyn"], "--quiet"]) == 0
    w["report"] = str(root / "report.json")
    with contextlib.redirect_stdout(io.StringIO()):
        assert main([*EVAL, "--expert", "--out", w["report"]]) == 0
    w["mine"] = str(root / "mine")
    Path(w["mine"]).mkdir()
    (Path(w["mine"]) / "notes.txt").write_text("my notes\n")
    (Path(w["mine"]) / "table1.md").write_text("my table\n")
    (Path(w["mine"]) / "config.json").write_text('{"level": "goto", "results": {}}\n')
    (Path(w["mine"]) / "stages").mkdir()
    w["myjson"] = str(root / "myreport.json")
    Path(w["myjson"]).write_text('{"level": "goto", "results": {"mine": 1}}')
    w["file"] = str(root / "a-file")
    Path(w["file"]).write_text("a regular file\n")
    return w


def snapshot(root: Path) -> dict[str, str]:
    files = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        if rel.startswith("cases/") or rel == "cases":
            continue
        if p.is_symlink() or p.is_dir():
            files[rel] = "dir"
        elif p.is_file():
            files[rel] = hashlib.sha1(p.read_bytes()).hexdigest()
    return files


# --- helpers making a case's inputs ---------------------------------------------------------------

def case_dir(w, name: str) -> Path:
    path = Path(w["cases"]) / name
    path.mkdir(parents=True, exist_ok=True)
    return path


def copy_of(source: str, edit: Callable[[Path], None] | None = None, key: str = "x"):
    def setup(w, name):
        target = case_dir(w, name) / Path(w[source]).name
        shutil.copytree(w[source], target, symlinks=True)
        if edit:
            edit(target)
        return {key: str(target)}
    return setup


def edit_ckpt(change: Callable[[dict], None], file: str = "best.pt"):
    def edit(run: Path):
        import torch

        ckpt = torch.load(run / file, weights_only=True)
        change(ckpt)
        torch.save(ckpt, run / file)
    return edit


def edit_attrs(change):
    def edit(ds: Path):
        meta = json.loads((ds / "zarr.json").read_text())
        change(meta["attributes"])
        (ds / "zarr.json").write_text(json.dumps(meta))
    return edit


def edit_json(file: str, change):
    def edit(path: Path):
        target = path / file if file else path
        record = json.loads(target.read_text())
        result = change(record)
        target.write_text(json.dumps(record if result is None else result))
    return edit


def flip(file: str, at: float):
    """One byte of ``file`` (relative; a glob's first match) inverted at fraction ``at`` of its length."""
    def edit(path: Path):
        target = next(p for p in sorted(path.glob(file)) if p.is_file()) if "*" in file else path / file
        raw = bytearray(target.read_bytes())
        raw[min(len(raw) - 1, int(len(raw) * at))] ^= 0xFF
        target.write_bytes(bytes(raw))
    return edit


def hold_lock(target: str, pid: int = 1, host: str | None = None):
    def setup(w, name):
        from ucap.core.locks import lock_path

        out = case_dir(w, name) / target
        path = lock_path(out)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({"pid": pid, "host": host or socket.gethostname(), "since": "now", "token": "t"}))
        return {"x": str(out)}
    return setup


def files(**contents):
    def setup(w, name):
        d = case_dir(w, name)
        for rel, text in contents.items():
            p = d / rel.replace("__", "/")
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_text(text)
        return {"x": str(d)}
    return setup


def loop(w, name):
    d = case_dir(w, name)
    (d / "loopA").symlink_to(d / "loopB")
    (d / "loopB").symlink_to(d / "loopA")
    return {"x": str(d / "loopA")}


def out_in_case(w, name):
    return {"x": str(case_dir(w, name) / "out")}


def minari_edited(change):
    def setup(w, name):
        from ucap.data.minari import export_minari

        d = case_dir(w, name)
        with contextlib.redirect_stderr(io.StringIO()):
            exported = export_minari(w["goto"], d / "minari")
        change(exported)
        return {"x": str(exported), "y": str(d / "back.zarr")}
    return setup


def h5_edit(key: str, value):
    def change(exported: Path):
        import h5py

        with h5py.File(exported / "data" / "main_data.hdf5", "r+") as f:
            name = sorted(f.keys())[0]
            node = f[name]
            for part in key.split("/"):
                node = node[part]
            array = node[()]
            array.flat[0] = value
            node[...] = array
    return change


# --- act(): the Python API ------------------------------------------------------------------------

def act_case(change, ok=False):
    def call(w):
        from ucap.act.agent import load_agent
        from ucap.world.envs import make_env

        if "agent" not in w:
            w["agent"] = load_agent(policy=w["il"], embodiment="standard")
        obs = make_env("goto").reset(seed=3)[0]
        action = w["agent"].act(change(obs))
        assert 0 <= int(action) < 19
    return call


def image_with(fn):
    def change(obs):
        image = obs["image"].copy()
        fn(image)
        return {**obs, "image": image}
    return change


def _agent_cell(image):
    import numpy as np

    return tuple(np.argwhere(image[..., 0] == 10)[0])


def _two_agents(image):
    x, y = _agent_cell(image)
    image[(x + 1) % image.shape[0] or 1, 1] = image[x, y]


def _no_agent(image):
    x, y = _agent_cell(image)
    image[x, y] = (1, 0, 0)


# --- the cases ------------------------------------------------------------------------------------

def cases() -> list[Case]:
    import numpy as np

    C = []

    def add(cls, name, run, **kw):
        C.append(Case(cls, name, run, **kw))

    # bounds: every size option, refused before any work
    for name, args, needle in [
        ("evaluate-episodes-zero", [*EVAL, "--expert", "--episodes", "0"], "--episodes"),
        ("evaluate-episodes-negative", [*EVAL, "--expert", "--episodes", "-3"], "--episodes"),
        ("evaluate-episodes-huge", [*EVAL, "--expert", "--episodes", "10000000000"], "<= 100000"),
        ("evaluate-episodes-text", [*EVAL, "--expert", "--episodes", "many"], "--episodes"),
        ("expert-episodes-huge", ["expert", "--level", "goto", "--episodes", "10000000000"], "<="),
        ("nfe-zero", [*EVAL, "--planner", "{planner}", "--ivd", "{ivd}", "--nfe", "0"], "--nfe"),
        ("nfe-huge", [*EVAL, "--planner", "{planner}", "--ivd", "{ivd}", "--nfe", "1000000"], "<= 1000"),
        ("candidates-huge", [*EVAL, "--planner", "{planner}", "--ivd", "{ivd}", "--candidates", "5000"], "<= 64"),
        ("execute-zero", [*EVAL, "--planner", "{planner}", "--ivd", "{ivd}", "--execute", "0"], "--execute"),
        ("batch-size-zero", [*IL, "--data", "{goto}", "--out", "{x}", "--batch-size", "0"], "--batch-size"),
        ("batch-size-huge", [*IL, "--data", "{goto}", "--out", "{x}", "--batch-size", "10000000000"], "<= 65536"),
        ("il-channels-huge", [*IL, "--data", "{goto}", "--out", "{x}", "--channels", "10000000"], "<= 1024"),
        ("il-channels-zero", [*IL, "--data", "{goto}", "--out", "{x}", "--channels", "0"], "--channels"),
        ("ivd-channels-huge", [*IVD, "--data", "{goto}", "--out", "{x}", "--channels", "1000000"], "<= 1024"),
        ("ivd-blocks-huge", [*IVD, "--data", "{goto}", "--out", "{x}", "--blocks", "100000"], "<= 64"),
        ("ivd-too-big-for-memory", [*IVD, "--data", "{goto}", "--out", "{x}", "--channels", "1024", "--blocks",
                                    "64"], "of memory"),
        ("planner-window-huge", [*PLANNER, "--data", "{goto}", "--out", "{x}", "--window", "1000"], "<= 64"),
        ("planner-window-past-grid", [*PLANNER, "--data", "{goto}", "--out", "{x}", "--window", "9"],
         "larger than the grid"),
        ("planner-noise-draws-huge", [*PLANNER, "--data", "{goto}", "--out", "{x}", "--noise-draws", "1000000"],
         "--noise-draws"),
        ("planner-distill-nfe-huge", [*PLANNER, "--data", "{goto}", "--out", "{x}", "--distill", "{planner}",
                                      "--distill-nfe", "1000000"], "--distill-nfe"),
        ("steps-zero", [*IL, "--data", "{goto}", "--out", "{x}", "--steps", "0"], "--steps"),
        ("warmup-negative", [*IL, "--data", "{goto}", "--out", "{x}", "--warmup", "-1"], "--warmup"),
        ("generate-episodes-huge", [*GEN, "--episodes", "1000000000000", "--out", "{x}"], "--episodes"),
        ("generate-episodes-zero", [*GEN, "--episodes", "0", "--out", "{x}"], "--episodes"),
        ("generate-workers-huge", [*GEN, "--workers", "1000000", "--out", "{x}"], "<= 512"),
        ("generate-workers-zero", [*GEN, "--workers", "0", "--out", "{x}"], "--workers"),
        ("generate-min-length-unreachable", [*GEN, "--min-length", "1000000", "--out", "{x}"], "--min-length"),
        ("generate-seed-negative", [*GEN, "--seed", "-1", "--out", "{x}"], "--seed"),
        ("generate-shard-zero-of-zero", [*GEN, "--shard", "0/0", "--out", "{x}"], "--shard"),
        ("generate-shard-past", [*GEN, "--shard", "3/2", "--out", "{x}"], "--shard"),
        ("examples-per-agent-huge", ["data", "examples", "--level", "goto", "--per-agent", "1000000000000",
                                     "--out", "{x}"], "--per-agent"),
        ("render-budget-huge", ["render", "--level", "goto", "--expert", "--budget", "1000000000000", "--out",
                                "{x}.gif"], "--budget"),
        ("reproduce-seeds-huge", ["reproduce", "table1", "--preset", "demo", "--seeds", "1000000", "--out", "{x}",
                                  "--write-only"], "--seeds"),
        ("reproduce-workers-huge", ["reproduce", "table1", "--preset", "demo", "--workers", "100000", "--out",
                                    "{x}"], "<= 512"),
        ("reproduce-transfer-n-huge", ["reproduce", "transfer", "--preset", "demo", "--transfer-n",
                                       "10,1000000000000", "--out", "{x}", "--write-only"], "more than the demo data's"),
        ("reproduce-episodes-huge", ["reproduce", "table1", "--preset", "demo", "--episodes", "10000000000",
                                     "--out", "{x}"], "<= 100000"),
        ("finetune-steps-zero", ["finetune", "il", "--from", "{il}", "--data", "{goto}", "--agent", "standard",
                                 "--steps", "0", "--out", "{x}", "--quiet"], "--steps"),
    ]:
        add("bounds", name, args, needle=needle, setup=out_in_case)
    add("bounds", "il-channels-1024-fits", [*IL, "--data", "{goto}", "--out", "{x}", "--channels", "256",
                                            "--batch-size", "4"], ok=True, setup=out_in_case)
    add("bounds", "generate-block-size-past-the-episodes", [*GEN, "--block-size", "1000000000000", "--out", "{x}"],
        ok=True, setup=out_in_case)
    add("bounds", "planner-window-8-fits", [*PLANNER, "--data", "{goto}", "--out", "{x}", "--window", "8"], ok=True,
        setup=out_in_case)

    # NaN and inf
    for option, value, base in [("--lr", "nan", IL), ("--lr", "inf", IL), ("--lr", "-inf", IL), ("--ema", "nan", IL),
                                ("--grad-clip", "inf", IL), ("--grad-clip", "nan", IL), ("--weight-decay", "nan", IL),
                                ("--goal-loss", "nan", IL), ("--max-minutes", "nan", IL),
                                ("--max-minutes", "inf", IL), ("--noise-mean", "nan", PLANNER),
                                ("--noise-std", "inf", PLANNER), ("--route-loss", "nan", PLANNER),
                                ("--goal-loss", "inf", PLANNER)]:
        add("NaN/inf", f"{base[1]}{option}-{value}", [*base, "--data", "{goto}", "--out", "{x}", option, value],
            needle=option, setup=out_in_case)
    add("NaN/inf", "finetune-replay-fraction-nan", ["finetune", "il", "--from", "{il}", "--data", "{goto}",
                                                    "--agent", "standard", "--replay-fraction", "nan", "--out",
                                                    "{x}", "--quiet"], needle="--replay-fraction", setup=out_in_case)
    add("NaN/inf", "checkpoint-weights-nan", [*EVAL, "--policy", "{x}"], needle="checksum",
        setup=copy_of("il", edit_ckpt(lambda c: next(iter(c["ema"].values())).fill_(float("nan")))))

    # act(): malformed observations
    for name, change, ok in [
        ("valid", lambda o: o, True),
        ("more-distractors", lambda o: __import__("ucap.world.envs", fromlist=["make_env"]).make_env(
            "goto-distractor").reset(seed=2)[0], True),
        ("none", lambda o: None, False),
        ("a-list", lambda o: [o["image"], o["direction"], o["mission"]], False),
        ("no-image", lambda o: {k: v for k, v in o.items() if k != "image"}, False),
        ("no-mission", lambda o: {k: v for k, v in o.items() if k != "mission"}, False),
        ("image-float", lambda o: {**o, "image": o["image"].astype(np.float64)}, False),
        ("image-int64", lambda o: {**o, "image": o["image"].astype(np.int64)}, False),
        ("image-nested-list", lambda o: {**o, "image": o["image"].tolist()}, False),
        ("image-2d", lambda o: {**o, "image": o["image"][..., 0]}, False),
        ("image-4-channels", lambda o: {**o, "image": np.concatenate([o["image"], o["image"][..., :1]], -1)}, False),
        ("image-transposed-channels", lambda o: {**o, "image": np.ascontiguousarray(o["image"].transpose(2, 0, 1))},
         False),
        ("image-empty", lambda o: {**o, "image": np.zeros((0, 0, 3), np.uint8)}, False),
        ("image-code-255", image_with(lambda im: im.__setitem__((0, 0, 0), 255)), False),
        ("image-colour-200", image_with(lambda im: im.__setitem__((0, 0, 1), 200)), False),
        ("image-state-9", image_with(lambda im: im.__setitem__((0, 0, 2), 9)), False),
        ("two-agents", image_with(_two_agents), False),
        ("no-agent", image_with(_no_agent), False),
        ("direction-5", lambda o: {**o, "direction": 5}, False),
        ("direction-negative", lambda o: {**o, "direction": -1}, False),
        ("direction-text", lambda o: {**o, "direction": "0"}, False),
        ("direction-float-nan", lambda o: {**o, "direction": float("nan")}, False),
        ("direction-true", lambda o: {**o, "direction": True}, False),
        ("mission-none", lambda o: {**o, "mission": None}, False),
        ("mission-empty", lambda o: {**o, "mission": ""}, False),
        ("mission-pickup", lambda o: {**o, "mission": "pick up the red ball"}, False),
        ("mission-bytes", lambda o: {**o, "mission": o["mission"].encode()}, False),
        ("grid-19x19", lambda o: __import__("ucap.world.envs", fromlist=["make_env"]).make_env(
            "goto-distractor-large").reset(seed=1)[0], False),
    ]:
        add("act() observations", name, act_case(change), ok=ok)

    # flipped bytes
    for name, source, file, at, args in [
        ("il-best-10pc", "il", "best.pt", 0.1, [*EVAL, "--policy", "{x}"]),
        ("il-best-50pc", "il", "best.pt", 0.5, [*EVAL, "--policy", "{x}"]),
        ("il-best-90pc", "il", "best.pt", 0.9, [*EVAL, "--policy", "{x}"]),
        ("il-last-resume", "il", "last.pt", 0.5, [*IL, "--data", "{goto}", "--out", "{x}", "--resume", "--steps",
                                                  "4"]),
        ("ivd-best", "ivd", "best.pt", 0.5, [*EVAL, "--oracle-planner", "--ivd", "{x}"]),
        ("planner-best", "planner", "best.pt", 0.5, [*EVAL, "--planner", "{x}", "--ivd", "{ivd}"]),
        ("planner-info", "planner", "best.pt", 0.6, ["info", "{x}/best.pt"]),
        ("dataset-frames-chunk", "goto", "frames/c/*/*/*/*", 0.5, [*IL, "--data", "{x}", "--out", "{x}.run"]),
        ("dataset-actions-chunk", "goto", "actions/c/*", 0.5, ["data", "info", "{x}"]),
        ("dataset-zarr-json", "goto", "zarr.json", 0.5, ["data", "info", "{x}"]),
        ("dataset-episode-agent", "goto", "episode_agent/c/*", 0.5, ["data", "info", "{x}"]),
        ("dynamics-json", "dyn", "dynamics.json", 0.5, [*EVAL, "--planner", "{planner}", "--ivd", "{ivd}",
                                                        "--dynamics-model", "{x}"]),
        ("shard-json", "shard0", "shard.json", 0.5, ["data", "merge", "{x}", "{shard1}", "--out", "{x}.m"]),
        ("il-config-json", "il", "config.json", 0.3, [*IL, "--data", "{goto}", "--out", "{x}", "--resume",
                                                     "--steps", "4"]),
    ]:
        add("flipped bytes", name, args, setup=copy_of(source, flip(file, at)))
    # the zip directory's comment length: a byte no reader uses, so what is loaded is still what was saved
    add("flipped bytes", "il-best-last-byte", [*EVAL, "--policy", "{x}"], ok=True,
        setup=copy_of("il", flip("best.pt", 1.0)))
    add("flipped bytes", "report-flipped-force", [*EVAL, "--expert", "--out", "{x}/r.json", "--force"],
        setup=lambda w, n: (shutil.copy(w["report"], case_dir(w, n) / "r.json"),
                            flip("r.json", 0.5)(case_dir(w, n)), {"x": str(case_dir(w, n))})[-1])

    # kill -9, then --resume (or the same command again)
    for name, args, marker, again in [
        ("train-il", [*IL, "--steps", "3000", "--ckpt-every", "5", "--val-every", "5"], "last.pt", ["--resume",
                                                                                                    "--steps", "12"]),
        ("train-ivd", [*IVD, "--steps", "3000", "--ckpt-every", "5", "--val-every", "5"], "last.pt",
         ["--resume", "--steps", "12"]),
        ("train-planner", [*PLANNER, "--steps", "3000", "--ckpt-every", "3", "--val-every", "3"], "last.pt",
         ["--resume", "--steps", "6"]),
        ("generate", ["data", "generate", "--level", "goto", "--agent", "standard", "--episodes", "400",
                      "--block-size", "20", "--quiet"], ".parts", []),
    ]:
        add("kill -9 then --resume", name, killed_then_again(args, marker, again), ok=True)

    # metadata edits: every byte a command trusts is under a digest
    for name, source, edit, args in [
        ("ckpt-level", "il", edit_ckpt(lambda c: c.update(level="goto-distractor")),
         ["evaluate", "--level", "goto-distractor", "--policy", "{x}", "--episodes", "1", "--quiet"]),
        ("ckpt-missions-reversed", "il", edit_ckpt(lambda c: c.update(missions=c["missions"][::-1])),
         [*EVAL, "--policy", "{x}"]),
        ("ckpt-format", "il", edit_ckpt(lambda c: c.update(format="ucap-ivd")), [*EVAL, "--policy", "{x}"]),
        ("ckpt-config", "il", edit_ckpt(lambda c: c.update(policy_config=c["policy_config"].replace(
            '"channels": 8', '"channels": 9'))), [*EVAL, "--policy", "{x}"]),
        ("ckpt-embodiments", "il", edit_ckpt(lambda c: c.update(embodiments=[])), [*EVAL, "--policy", "{x}"]),
        ("ckpt-digest-deleted", "il", edit_ckpt(lambda c: (c.pop("sha256", None), c.update(level="x"))),
         [*EVAL, "--policy", "{x}"]),
        ("ivd-ckpt-agent", "ivd", edit_ckpt(lambda c: c.update(agent="wsad")),
         [*EVAL, "--oracle-planner", "--ivd", "{x}"]),
        ("planner-ckpt-level", "planner", edit_ckpt(lambda c: c.update(level="goto-distractor")),
         [*EVAL, "--planner", "{x}", "--ivd", "{ivd}"]),
        ("dataset-level", "goto", edit_attrs(lambda a: a.update(level="goto-distractor")), ["data", "info", "{x}"]),
        ("dataset-missions", "goto", edit_attrs(lambda a: a.update(missions=a["missions"][::-1])),
         [*IL, "--data", "{x}", "--out", "{x}.run"]),
        ("dataset-grid", "goto", edit_attrs(lambda a: a.update(grid=[9, 9])), ["data", "info", "{x}"]),
        ("dataset-split", "test", edit_attrs(lambda a: a.update(split="train")),
         [*IL, "--data", "{x}", "--out", "{x}.run"]),
        ("dataset-digest-deleted-level", "goto",
         edit_attrs(lambda a: (a.pop("attrs_sha256"), a.update(level="goto-distractor"))), ["data", "info", "{x}"]),
        ("dataset-checksums-emptied", "goto", edit_attrs(lambda a: a.update(checksums={})), ["data", "info", "{x}"]),
        ("dynamics-level", "dyn", edit_json("dynamics.json", lambda r: r["meta"].update(level="goto-distractor")),
         [*EVAL, "--planner", "{planner}", "--ivd", "{ivd}", "--dynamics-model", "{x}"]),
        ("dynamics-tables-emptied", "dyn", edit_json("dynamics.json", lambda r: r.update(motion=[], stay=[])),
         [*EVAL, "--planner", "{planner}", "--ivd", "{ivd}", "--dynamics-model", "{x}"]),
        ("dynamics-digest-deleted", "dyn", edit_json("dynamics.json", lambda r: r.pop("sha256")),
         [*EVAL, "--planner", "{planner}", "--ivd", "{ivd}", "--dynamics-model", "{x}"]),
        ("shard-config", "shard0", edit_json("shard.json", lambda r: r["config"].update(episodes=80)),
         ["data", "merge", "{x}", "{shard1}", "--out", "{x}.m"]),
        ("shard-a-list", "shard0", edit_json("shard.json", lambda r: []),
         ["data", "merge", "{x}", "{shard1}", "--out", "{x}.m"]),
    ]:
        add("metadata edits", name, args, setup=copy_of(source, edit))
    # config.json is the run's record for people: the sealed checkpoint decides what a resume must match
    add("metadata edits", "run-config-edited-resume", [*IL, "--data", "{goto}", "--out", "{x}", "--resume", "--steps",
                                                       "4"], ok=True,
        setup=copy_of("il", edit_json("config.json", lambda r: r["train"].update(lr=0.5))))
    add("metadata edits", "run-config-edited-resume-other-lr", [*IL, "--data", "{goto}", "--out", "{x}", "--resume",
                                                                "--steps", "4", "--lr", "0.5"], needle="--lr",
        setup=copy_of("il", edit_json("config.json", lambda r: r["train"].update(lr=0.5))))
    add("metadata edits", "report-level-edited-force", [*EVAL, "--expert", "--out", "{x}/r.json", "--force"],
        needle="not a ucap evaluation report",
        setup=lambda w, n: (shutil.copy(w["report"], case_dir(w, n) / "r.json"),
                            edit_json("r.json", lambda r: r.update(level="gd"))(case_dir(w, n)),
                            {"x": str(case_dir(w, n))})[-1])
    for name, change, needle in [("action-99", h5_edit("actions", 99), ""),
                                 ("image-code-200", h5_edit("observations/image", 200), ""),
                                 ("mission-changed", h5_edit("actions", 1), "")]:
        add("metadata edits", f"minari-{name}", ["data", "import", "--format", "minari", "{x}", "--out", "{y}"],
            needle=needle, setup=minari_edited(change))

    # splits stay split
    for name, args, needle in [
        ("il-on-test", [*IL, "--data", "{test}", "--out", "{x}"], "test layouts"),
        ("ivd-on-test", [*IVD, "--data", "{test}", "--out", "{x}"], "test layouts"),
        ("planner-on-test", [*PLANNER, "--data", "{test}", "--out", "{x}"], "test layouts"),
        ("dynamics-on-test", ["train", "dynamics", "--data", "{test}", "--out", "{x}", "--quiet"], "test layouts"),
        ("finetune-on-test", ["finetune", "il", "--from", "{il}", "--data", "{test}", "--agent", "standard",
                              "--steps", "1", "--out", "{x}", "--quiet"], "test layouts"),
        ("il-val-is-test", [*IL, "--data", "{goto}", "--val-data", "{test}", "--out", "{x}"], "test"),
        ("il-val-is-train", [*IL, "--data", "{goto}", "--val-data", "{goto}", "--out", "{x}"], "shares"),
        ("ivd-val-is-train", [*IVD, "--data", "{goto}", "--val-data", "{goto}", "--out", "{x}"], "shares"),
        ("planner-val-is-train", [*PLANNER, "--data", "{goto}", "--val-data", "{goto}", "--out", "{x}"], "shares"),
        ("mix-with-itself", ["data", "mix", "{goto}", "{goto}", "--out", "{x}"], ""),
    ]:
        add("splits", name, args, needle=needle, setup=out_in_case)
    add("splits", "mix-with-test-then-train", mix_then_train, needle="test layouts")
    add("splits", "il-with-val-split", [*IL, "--data", "{goto}", "--val-data", "{val}", "--out", "{x}"], ok=True,
        setup=out_in_case)

    # markers and ownership: ucap replaces only what it wrote
    for name, args, needle in [
        ("evaluate-force-over-users-json", [*EVAL, "--expert", "--out", "{myjson}", "--force"], "not a ucap"),
        ("evaluate-over-users-json", [*EVAL, "--expert", "--out", "{myjson}"], "--force"),
        ("render-force-over-users-gif", ["render", "--level", "goto", "--expert", "--out", "{mine}/notes.txt",
                                         "--force"], "GIF"),
        ("sample-force-over-users-png", ["sample", "--planner", "{planner}", "--out", "{x}", "--force"], "PNG"),
        ("train-il-into-users-dir", [*IL, "--data", "{goto}", "--out", "{mine}"], "holds no ucap-il run"),
        ("train-il-resume-users-dir", [*IL, "--data", "{goto}", "--out", "{mine}", "--resume"], "holds no"),
        ("train-ivd-into-users-dir", [*IVD, "--data", "{goto}", "--out", "{mine}"], "holds no"),
        ("train-planner-into-users-dir", [*PLANNER, "--data", "{goto}", "--out", "{mine}"], "holds no"),
        ("train-dynamics-into-users-dir", ["train", "dynamics", "--data", "{goto}", "--out", "{mine}", "--quiet"],
         ""),
        ("train-il-into-an-ivd-run", [*IL, "--data", "{goto}", "--out", "{ivd}", "--resume"], ""),
        ("finetune-into-users-dir", ["finetune", "il", "--from", "{il}", "--data", "{goto}", "--agent", "standard",
                                     "--steps", "1", "--out", "{mine}", "--quiet"], "holds no"),
        ("reproduce-into-users-dir", ["reproduce", "table1", "--preset", "demo", "--out", "{mine}"],
         "not a ucap reproduce directory"),
        ("generate-into-users-dir", [*GEN, "--out", "{mine}"], ""),
        ("generate-over-a-dataset-of-another-config", [*GEN, "--out", "{goto}"], ""),
        ("mix-into-users-dir", ["data", "mix", "{goto}", "{wsad}", "--out", "{mine}"], ""),
        ("merge-into-users-dir", ["data", "merge", "{shard0}", "{shard1}", "--out", "{mine}"], ""),
        ("examples-into-users-dir", ["data", "examples", "--level", "goto", "--out", "{mine}"], ""),
        ("import-into-users-dir", ["data", "import", "--format", "minari", "{goto}", "--out", "{mine}"], ""),
        ("export-into-a-dataset", ["data", "export", "--format", "minari", "{goto}", "--out", "{wsad}"], ""),
        ("cache-export-into-users-dir", ["cache", "export", "{mine}", "{x}"], ""),
        ("train-il-out-is-the-data", [*IL, "--data", "{goto}", "--out", "{goto}"], "inside"),
        ("train-dynamics-out-inside-data", ["train", "dynamics", "--data", "{goto}", "--out", "{goto}/dyn",
                                            "--quiet"], "inside"),
        ("generate-inside-a-dataset", [*GEN, "--out", "{goto}/inner.zarr"], "inside"),
    ]:
        add("markers/ownership", name, args, needle=needle,
            setup=(lambda w, n: {"x": str(Path(w["mine"]) / "table1.md") if "sample" in n else
                                 str(case_dir(w, n) / "dest")}))
    add("markers/ownership", "train-il-out-inside-a-run", [*IL, "--data", "{goto}", "--out", "{il}/sub"], ok=True)
    add("markers/ownership", "export-into-a-new-dir", ["data", "export", "--format", "minari", "{goto}", "--out",
                                                       "{x}"], ok=True, setup=out_in_case)
    add("markers/ownership", "evaluate-force-over-its-report", [*EVAL, "--expert", "--out", "{x}/r.json",
                                                                "--force"], ok=True,
        setup=lambda w, n: (shutil.copy(w["report"], case_dir(w, n) / "r.json"), {"x": str(case_dir(w, n))})[-1])

    # locks: every writer takes its output's lock
    for name, args in [
        ("generate", [*GEN, "--out", "{x}"]), ("shard", [*GEN, "--shard", "0/2", "--out", "{x}"]),
        ("mix", ["data", "mix", "{goto}", "{wsad}", "--out", "{x}"]),
        ("merge", ["data", "merge", "{shard0}", "{shard1}", "--out", "{x}"]),
        ("examples", ["data", "examples", "--level", "goto", "--out", "{x}"]),
        ("train-il", [*IL, "--data", "{goto}", "--out", "{x}"]), ("train-ivd", [*IVD, "--data", "{goto}", "--out",
                                                                             "{x}"]),
        ("train-planner", [*PLANNER, "--data", "{goto}", "--out", "{x}"]),
        ("train-dynamics", ["train", "dynamics", "--data", "{goto}", "--out", "{x}", "--quiet"]),
        ("finetune", ["finetune", "il", "--from", "{il}", "--data", "{goto}", "--agent", "standard", "--steps", "1",
                      "--out", "{x}", "--quiet"]),
    ]:
        add("locks", f"{name}-held-by-a-live-process", args, needle=LOCKED, setup=hold_lock("out"))
    add("locks", "import-held-by-a-live-process", ["data", "import", "--format", "minari", "{y}", "--out", "{x}"],
        needle=LOCKED, setup=lambda w, n: {"y": minari_edited(lambda e: None)(w, n)["x"], **hold_lock("out")(w, n)})
    add("locks", "export-held-by-a-live-process", ["data", "export", "--format", "minari", "{goto}", "--out",
                                                   "{x}", "--id", "ucap/goto/out-v0"], needle=LOCKED,
        setup=lambda w, n: (hold_lock("ucap/goto/out-v0")(w, n), {"x": str(case_dir(w, n))})[-1])
    add("locks", "train-il-lock-of-another-host", [*IL, "--data", "{goto}", "--out", "{x}"], needle="on another-host",
        setup=hold_lock("out", pid=4242, host="another-host"))
    # by design a reproduce --out is shared by pipelines run together: each stage takes its own lock instead
    add("locks", "reproduce-write-only-beside-another", ["reproduce", "table1", "--preset", "demo", "--out", "{x}",
                                                         "--write-only"], ok=True, setup=hold_lock("out"))
    add("locks", "train-il-stale-lock-taken-over", [*IL, "--data", "{goto}", "--out", "{x}"], ok=True,
        setup=hold_lock("out", pid=_dead_pid()))
    add("locks", "generate-stale-lock-taken-over", [*GEN, "--out", "{x}"], ok=True, setup=hold_lock("out",
                                                                                                  pid=_dead_pid()))
    add("locks", "two-dynamics-at-once", two_at_once(["train", "dynamics", "--data", "{goto}", "--quiet"]),
        needle=LOCKED)
    add("locks", "two-generates-at-once", two_at_once([*GEN, "--episodes", "200", "--block-size", "20"]),
        needle=LOCKED)

    # what used to be tracebacks
    for name, args, setup in [
        ("data-is-a-file", [*IL, "--data", "{file}", "--out", "{x}"], out_in_case),
        ("data-missing", [*IL, "--data", "{root}/nothing.zarr", "--out", "{x}"], out_in_case),
        ("data-an-empty-dir", [*IL, "--data", "{x}", "--out", "{x}/run"], files()),
        ("data-a-run-dir", [*IL, "--data", "{il}", "--out", "{x}"], out_in_case),
        ("data-a-plain-zarr", [*IL, "--data", "{x}/plain.zarr", "--out", "{x}/run"], plain_zarr),
        ("planner-is-a-dataset", [*EVAL, "--planner", "{goto}", "--ivd", "{ivd}"], None),
        ("ivd-is-garbage", [*EVAL, "--oracle-planner", "--ivd", "{x}/best.pt"], files(best__pt="garbage")),
        ("policy-is-an-empty-dir", [*EVAL, "--policy", "{x}"], files()),
        ("policy-is-an-ivd", [*EVAL, "--policy", "{ivd}"], None),
        ("info-on-random-bytes", ["info", "{x}/x.pt"], files(x__pt="\x00\x01garbage")),
        ("info-on-an-empty-dir", ["info", "{x}"], files()),
        ("info-on-users-json", ["info", "{myjson}"], None),
        ("embodiments-missing-file", ["--embodiments", "{root}/none.toml", "agents"], None),
        ("embodiments-bad-toml", ["--embodiments", "{x}/a.toml", "agents"], files(a__toml="x = [")),
        ("embodiments-unknown-primitive", ["--embodiments", "{x}/a.toml", "agents"],
         files(a__toml='x = ["fly"]\n')),
        ("embodiments-bools", ["--embodiments", "{x}/a.json", "agents"], files(a__json='{"x": [true, false]}')),
        ("dynamics-string-ids", [*EVAL, "--planner", "{planner}", "--ivd", "{ivd}", "--dynamics-model", "{x}"],
         copy_of("dyn", edit_json("dynamics.json", lambda r: (r.pop("sha256"), r.pop("sealed"),
                                                               r["motion"][0].__setitem__(0, "x"))))),
        ("shard-json-string-numbers", ["data", "merge", "{x}", "{shard1}", "--out", "{x}.m"],
         copy_of("shard0", edit_json("shard.json", lambda r: (r.pop("sha256"), r.pop("sealed"),
                                                               r.update(shard=["0", "2"]))))),
        ("out-through-a-symlink-loop", [*GEN, "--out", "{x}"], loop),
        ("train-out-through-a-symlink-loop", [*IL, "--data", "{goto}", "--out", "{x}/run"], loop),
        ("out-name-too-long", [*GEN, "--out", "{x}/" + "n" * 300], files()),
        ("out-under-proc", [*GEN, "--out", "/proc/ucap-probe.zarr"], None),
        ("agent-unknown", [*GEN, "--agent", "moonwalker", "--out", "{x}"], out_in_case),
        ("agent-empty-definition", [*GEN, "--agent", "x=", "--out", "{x}"], out_in_case),
        ("level-unknown", ["expert", "--level", "goto-moon"], None),
        ("device-tpu", [*IL, "--data", "{goto}", "--out", "{x}", "--device", "tpu"], out_in_case),
        ("device-cuda-9", [*EVAL, "--planner", "{planner}", "--ivd", "{ivd}", "--device", "cuda:9"], None),
        ("full-disk-generate", full_disk([*GEN, "--episodes", "200", "--block-size", "20"]), None),
        ("full-disk-train-il", full_disk([*IL, "--data", "{goto}"]), None),
        ("full-disk-dynamics", full_disk(["train", "dynamics", "--data", "{goto}", "--quiet"]), None),
    ]:
        add("tracebacks", name, args, setup=setup)

    # leftovers: a refused or failed command leaves nothing
    for name, args, setup in [
        ("long-agent-name-ivds", [*IVD[:2], "--data", "{x}/long.zarr", "--agent", "all", "--out", "{x}/ivds",
                                  "--steps", "1", "--batch-size", "4", "--quiet"], long_agent),
        ("train-il-val-of-another-level", [*IL, "--data", "{goto}", "--val-data", "{gd}", "--out", "{x}"],
         out_in_case),
        ("dynamics-val-of-another-level", ["train", "dynamics", "--data", "{goto}", "--val-data", "{gd}", "--out",
                                           "{x}", "--quiet"], out_in_case),
        ("dynamics-empty-data", ["train", "dynamics", "--data", "", "--out", "{x}", "--quiet"], out_in_case),
        ("mix-of-another-grid", ["data", "mix", "{goto}", "{x}/large.zarr", "--out", "{x}/m.zarr"], large_grid),
        ("merge-one-shard-missing", ["data", "merge", "{shard0}", "--out", "{x}"], out_in_case),
        ("merge-a-shard-twice", ["data", "merge", "{shard0}", "{shard0}", "--out", "{x}"], out_in_case),
        ("import-a-dataset-not-minari", ["data", "import", "--format", "minari", "{goto}", "--out", "{x}"],
         out_in_case),
        ("examples-bad-agent", ["data", "examples", "--level", "goto", "--agent", "nope", "--out", "{x}"],
         out_in_case),
        ("sample-of-a-missing-planner", ["sample", "--planner", "{root}/none", "--out", "{x}.png"], out_in_case),
        ("render-of-a-missing-policy", ["render", "--level", "goto", "--policy", "{root}/none", "--out", "{x}.gif"],
         out_in_case),
        ("finetune-of-an-agent-not-in-data", ["finetune", "il", "--from", "{il}", "--data", "{goto}", "--agent",
                                              "wsad", "--steps", "1", "--out", "{x}", "--quiet"], out_in_case),
        ("ivd-agent-not-in-data", [*IVD[:2], "--data", "{goto}", "--agent", "wsad", "--steps", "1", "--out", "{x}",
                                   "--quiet"], out_in_case),
        ("reproduce-empty-train-agents", ["reproduce", "table1", "--preset", "demo", "--train-agents", "", "--out",
                                          "{x}"], out_in_case),
    ]:
        add("leftovers", name, args, setup=setup)

    # SIGTERM and Ctrl-C: one line, within seconds, nothing left
    term, intr = (signal.SIGTERM, 143, "ucap: terminated"), (signal.SIGINT, 130, "ucap: interrupted")
    for name, args, out, when, (sig, code, line) in [
        ("train-planner-term", [*PLANNER, "--data", "{goto}", "--out", "{cases}/sig-p/run", "--steps", "100000",
                                "--window", "8"], "{cases}/sig-p/run", "last", term),
        ("train-planner-term-early", [*PLANNER, "--data", "{goto}", "--out", "{cases}/sig-pe/run", "--steps",
                                      "100000"], "{cases}/sig-pe/run", 2.0, term),
        ("train-il-int", [*IL, "--data", "{goto}", "--out", "{cases}/sig-il/run", "--steps", "100000"],
         "{cases}/sig-il/run", "last", intr),
        ("generate-workers-term", [*GEN, "--episodes", "2000", "--block-size", "20", "--workers", "2", "--out",
                                   "{cases}/sig-g/d.zarr"], "{cases}/sig-g/d.zarr", "parts", term),
        ("generate-workers-int", [*GEN, "--episodes", "2000", "--block-size", "20", "--workers", "2", "--out",
                                  "{cases}/sig-gi/d.zarr"], "{cases}/sig-gi/d.zarr", "parts", intr),
        ("evaluate-term", [*EVAL, "--expert", "--episodes", "100000"], "{cases}/sig-e/x", 6.0, term),
        ("reproduce-term-early", ["reproduce", "table1", "--preset", "demo", "--workers", "2", "--out",
                                  "{cases}/sig-r1/run"], "{cases}/sig-r1/run", 8.0, term),
        ("reproduce-term", ["reproduce", "table1", "--preset", "demo", "--workers", "2", "--out",
                            "{cases}/sig-r2/run"], "{cases}/sig-r2/run", 25.0, term),
        ("reproduce-int", ["reproduce", "table1", "--preset", "demo", "--workers", "2", "--out",
                           "{cases}/sig-r3/run"], "{cases}/sig-r3/run", 25.0, intr),
    ]:
        add("SIGTERM", name, signal_case(args, out, when, sig, code, line), ok=True, passed="clear error")
    return C


def _dead_pid() -> int:
    proc = subprocess.Popen(["true"])
    proc.wait()
    return proc.pid


def signal_case(args, out, when, sig, code, line):
    def call(w):
        target = Path(out.format(**w))
        target.parent.mkdir(parents=True, exist_ok=True)
        if when == "last":
            trigger = lambda: (target / "last.pt").exists()  # noqa: E731
        elif when == "parts":
            trigger = lambda: len(list(target.with_name(target.name + ".parts").glob("*.npz"))) >= 1  # noqa: E731
        else:
            trigger = when
        signalled(args, sig, trigger, target, code, line)(w)
    return call


def killed_then_again(args, marker, again):
    """``ucap ARGS --out OUT`` killed by SIGKILL once ``marker`` exists in (or beside) OUT, then run again (with
    ``again``): it must finish, taking the dead process's lock over."""
    def call(w):
        from ucap.core.errors import UcapError

        out = case_dir(w, "kill9-" + "-".join(a for a in args[:2])) / "out"
        proc = ucap_process([*[a.format(**w) for a in args], *([] if "generate" in args else ["--data", w["goto"]]),
                             "--out", out])
        if marker.startswith("."):  # blocks written beside the output
            ready = lambda: len(list(out.with_name(out.name + marker).glob("*.npz"))) >= 2  # noqa: E731
        else:
            ready = (out / marker).exists
        deadline = time.time() + 180
        while not ready() and proc.poll() is None and time.time() < deadline:
            time.sleep(0.1)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        rerun = [*[a.format(**w) for a in args], *([] if "generate" in args else ["--data", w["goto"]]), "--out",
                 str(out)]
        if "generate" not in args:
            rerun = [a for a in rerun]
            steps = rerun.index("--steps")
            rerun[steps + 1] = again[again.index("--steps") + 1]
            rerun.append("--resume")
        result = run_cli(rerun, 300)
        if result.code != 0:
            raise UcapError(f"the run again: exit {result.code}: {result.err.strip()[-300:]} {result.traceback}")
        if "generate" in args:
            check = run_cli(["data", "info", str(out)], 60)
            if check.code != 0:
                raise UcapError(f"the dataset does not verify: {check.err}")
        if list(out.parent.glob("*.lock")):
            raise Leftover("a lock is left")
    return call


def mix_then_train(w):
    from ucap.core.errors import UcapError

    out = case_dir(w, "mix-then-train")
    result = run_cli(["data", "mix", w["goto"], w["test"], "--out", out / "m.zarr"], 60)
    if result.code != 0:
        raise UcapError(result.err.strip())
    result = run_cli([*IL, "--data", out / "m.zarr", "--out", out / "run"], 60)
    if result.traceback:
        raise RuntimeError(result.traceback)
    if result.code == 0:
        return
    shutil.rmtree(out / "m.zarr")
    if list(out.iterdir()):
        raise Leftover(str(list(out.iterdir())))
    out.rmdir()
    raise UcapError(result.err.strip().removeprefix("ucap: error: "))


def two_at_once(args):
    """Two processes writing one output at once: one must be refused (the other's lock)."""
    def call(w):
        from ucap.core.errors import UcapError

        out = case_dir(w, "two-" + args[1]) / "out"
        procs = [ucap_process([*[a.format(**w) for a in args], "--out", out]) for _ in range(2)]
        errs = [p.communicate(timeout=300)[1] for p in procs]
        codes = sorted(p.returncode for p in procs)
        if codes != [0, 1]:
            raise Unclear(f"exits {codes}: {errs}")
        refused = next(e for p, e in zip(procs, errs) if p.returncode == 1).strip().splitlines()
        if len(refused) != 1:
            raise Unclear(str(refused))
        raise UcapError(refused[0].removeprefix("ucap: error: "))
    return call


def full_disk(args):
    """``ucap ARGS --out OUT`` under ``ulimit -f`` (a file-size limit: writes past it fail as on a full disk)."""
    def call(w):
        from ucap.core.errors import UcapError

        out = case_dir(w, "full-disk-" + args[1]) / "out"
        env = {**os.environ, "PYTHONPATH": SRC}
        command = " ".join(f"'{a}'" for a in [PY, "-m", "ucap", *[a.format(**w) for a in args], "--out", str(out)])
        proc = subprocess.run(["bash", "-c", f"ulimit -f 4; exec {command}"], capture_output=True, text=True,
                              env=env, timeout=300)
        lines = proc.stderr.strip().splitlines()
        if "Traceback" in proc.stderr:
            raise RuntimeError(proc.stderr[-2000:])
        left = [p.name for p in out.parent.iterdir()]
        if proc.returncode == 0:
            return
        if left:
            raise Leftover(f"left {left}")
        if len(lines) != 1:
            raise Unclear(proc.stderr[-500:])
        raise UcapError(lines[0].removeprefix("ucap: error: "))
    return call


def plain_zarr(w, name):
    import zarr

    d = case_dir(w, name)
    zarr.open_group(str(d / "plain.zarr"), mode="w").create_array("a", shape=(3,), dtype="int8")
    return {"x": str(d)}


def long_agent(w, name):
    from ucap.data.generate import GenerationConfig, generate

    d = case_dir(w, name)
    generate(GenerationConfig("goto", "a" * 251 + "=forward,left,right", 4, block_size=4), d / "long.zarr", workers=1)
    return {"x": str(d)}


def large_grid(w, name):
    from ucap.data.generate import GenerationConfig, generate

    d = case_dir(w, name)
    generate(GenerationConfig("goto-distractor-large", "standard", 2, block_size=2), d / "large.zarr", workers=1)
    return {"x": str(d)}


# --- classification ---------------------------------------------------------------------------------

def classify(case: Case, result: Result, lost: list, left: list) -> tuple[str, str]:
    """The outcome of ``case`` and, where it is not as it should be, why."""
    if result.hang:
        return "hang", ""
    if lost:
        return "data loss", f"changed {lost[:4]}"
    if result.traceback or "Traceback (most recent call last)" in result.err:
        return "traceback", (result.traceback or result.err).strip().splitlines()[-1][:200]
    lines = [line for line in result.err.strip().splitlines() if not line.startswith("ucap: note:")]
    if case.ok:
        if result.code == 0 and not left:
            return case.passed, ""
        if result.code == 0:
            return "leftover", f"left {left[:4]}"
        return "silent or wrong", f"a valid request refused: {result.err.strip()[-300:]}"
    if result.code == 0:
        return "silent or wrong", f"accepted: {result.err.strip()[-200:]}"
    if left:
        return "leftover", f"left {left[:4]}"
    if (len(lines) == 1 and lines[0].startswith("ucap: error:") and case.needle in lines[0]
            and result.code in (1, 2)):
        return "clear error", ""
    return "silent or wrong", f"unclear: exit {result.code}, {result.err.strip()[-300:]!r}"


def run_case(case: Case, w: dict, root: Path) -> tuple[str, str]:
    before = snapshot(root)
    fill = dict(w)
    if case.setup:
        fill.update(case.setup(w, case.name))
    before_cases = {p for p in Path(w["cases"]).rglob("*")}
    if callable(case.run):
        try:
            result = run_call(case.run, fill, case.timeout)
        except Exception as error:  # raised by the probe's own checks
            result = Result(None, "", traceback=repr(error))
        if result.traceback and "Leftover(" in result.traceback:
            return "leftover", result.traceback[-300:]
        if result.traceback and "Unclear(" in result.traceback:
            return "silent or wrong", result.traceback[-300:]
    else:
        result = run_cli([a.format(**fill) for a in case.run], case.timeout)
    after = snapshot(root)
    lost = [p for p, digest in before.items() if after.get(p) != digest]
    new = [str(p) for p in Path(w["cases"]).rglob("*") if p not in before_cases]
    new += [p for p in after if p not in before]
    if case.ok:  # what a valid run wrote is its output; only stray locks and temporary files are left over
        new = [p for p in new if p.endswith((".lock", ".tmp"))]
    if callable(case.run) and not case.setup:  # it made its own directory, and checks what it leaves itself
        new = [p for p in new if not p.startswith(w["cases"])]
    outcome = classify(case, result, lost, new)
    for p in after:  # the world back as it was, for the next case
        if p not in before and (root / p).exists():
            (shutil.rmtree if (root / p).is_dir() and not (root / p).is_symlink() else os.unlink)(root / p)
    return outcome


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", help="comma list of classes to run")
    parser.add_argument("--name", help="run only the cases whose name holds this")
    parser.add_argument("--list", action="store_true")
    args = parser.parse_args()
    all_cases = cases()
    if args.only:
        all_cases = [c for c in all_cases if c.cls in args.only.split(",")]
    if args.name:
        all_cases = [c for c in all_cases if args.name in c.name]
    if args.list:
        for c in all_cases:
            print(f"{c.cls:24} {c.name}")
        print(len(all_cases), "cases")
        return
    import torch

    torch.set_num_threads(1)
    root = Path(tempfile.mkdtemp(prefix="ucap-hostile-"))
    started = time.time()
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            w = build_world(root)
        print(f"world built in {time.time() - started:.0f} s; {len(all_cases)} cases", flush=True)
        counts: dict[str, Counter] = {}
        bad = []
        for case in all_cases:
            t0 = time.time()
            outcome, why = run_case(case, w, root)
            counts.setdefault(case.cls, Counter())[outcome] += 1
            good = outcome in ("clear error", "valid and fine")
            print(f"{'  ' if good else '!!'} {case.cls:22} {case.name:44} {outcome:16} {time.time() - t0:5.1f} s"
                  + (f"  {why}" if why and not good else ""), flush=True)
            if not good:
                bad.append((case, outcome, why))
    finally:
        shutil.rmtree(root, ignore_errors=True)
    print()
    print("| class | " + " | ".join(OUTCOMES) + " | total |")
    print("|---" * (len(OUTCOMES) + 2) + "|")
    total = Counter()
    for cls, counter in counts.items():
        total.update(counter)
        print(f"| {cls} | " + " | ".join(str(counter[o]) for o in OUTCOMES) + f" | {sum(counter.values())} |")
    print("| **all** | " + " | ".join(str(total[o]) for o in OUTCOMES) + f" | {sum(total.values())} |")
    print(f"\n{sum(total.values())} cases in {time.time() - started:.0f} s; {len(bad)} not as they should be")


if __name__ == "__main__":
    main()
