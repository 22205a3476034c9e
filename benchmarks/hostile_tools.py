"""The hostile probe's machinery (benchmarks/hostile_probe.py): running a case, and what cases are made of."""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import traceback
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


def _guarded(run: Callable[[io.StringIO], Result], timeout: int) -> Result:
    """``run(err)`` under a SIGALRM deadline: a hang or an escaping exception becomes its Result."""
    err = io.StringIO()
    previous = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(timeout)
    try:
        return run(err)
    except Hang:
        return Result(None, err.getvalue(), hang=True)
    except BaseException:
        return Result(None, err.getvalue(), traceback=traceback.format_exc())
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def run_cli(args: list[str], timeout: int) -> Result:
    from ucap.cli import main

    def run(err):
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
            try:
                code = main([str(a) for a in args])
            except SystemExit as exit_:
                code = exit_.code
        return Result(code, err.getvalue())

    return _guarded(run, timeout)


def run_call(call: Callable, w: dict, timeout: int) -> Result:
    from ucap.core.errors import UcapError

    def run(err):
        try:
            with contextlib.redirect_stderr(err):
                call(w)
            return Result(0, err.getvalue())
        except UcapError as error:
            return Result(1, err.getvalue() + f"ucap: error: {error}\n")

    return _guarded(run, timeout)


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

