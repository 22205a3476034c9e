"""One writer per output: an exclusive lock next to every dataset and run directory ucap writes.

Two commands writing one output at once would interleave blocks, checkpoints
and logs into something neither of them made. So every writer first creates
``OUT.lock`` beside its output with ``os.open(O_CREAT | O_EXCL)``, which only
one process can win, holding its pid and host, and removes it when done, also
on errors and Ctrl-C. Another writer is refused with one clear error naming
the holder. A process killed with ``kill -9`` cannot remove its lock: a lock
whose pid no longer runs on this host is stale and the next writer takes it
over (with a note); one from another host is never taken over (its process
cannot be checked), the user removes it.

The lock sits next to the output, not inside it, because datasets are
written elsewhere and renamed into place, and a failed run's directory is
removed while its lock is still held. A thread that holds a lock may take it
again (a pipeline stage's directory is locked around the trainer that locks
the same run directory); any other thread or process is refused.
"""

from __future__ import annotations

import json
import os
import socket
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from ucap.core.errors import UcapError

#: Locks this thread holds, with how many times it holds each (re-entrant within one thread only).
_held = threading.local()
#: The longest name of an output: a file system allows 255 bytes, and ``.parts`` goes beside it.
MAX_NAME = 249
#: How old a takeover marker must be before it counts as abandoned (a takeover takes microseconds).
_ABANDONED_TAKEOVER_S = 60


def check_output(out: str | Path, directory: bool = False) -> Path:
    """``out`` as an absolute path, after refusing one that cannot be written: under a regular file, or
    whose nearest existing parent is not writable. Called before any long work, so such a mistake costs
    nothing; it creates nothing."""
    out = Path(os.path.abspath(out))
    if not out.name:
        raise UcapError(f"{out} cannot be an output: name a file or directory under it")
    too_long = next((p.name for p in (out, *out.parents) if len(os.fsencode(p.name)) > MAX_NAME), None)
    if too_long is not None:
        raise UcapError(f"cannot write {out}: the name {too_long[:40]}... is longer than {MAX_NAME} bytes (with the "
                        ".lock, .tmp or .parts beside it, more than a file system allows); choose a shorter one")
    if directory and out.exists() and not out.is_dir():
        raise UcapError(f"cannot write {out}: it is a file, not a directory")
    parent = out
    while not parent.exists():  # also False under a regular file
        if os.path.lexists(parent):
            raise UcapError(f"cannot write {out}: {parent} is a symbolic link to nothing, or a loop of links")
        parent = parent.parent
    parent = out.parent if parent == out else parent
    if not parent.is_dir():
        raise UcapError(f"cannot write {out}: {parent} is a file, not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise UcapError(f"cannot write {out}: {parent} is not writable")
    inside = next((p for p in out.parents if (p / "zarr.json").is_file()), None)
    if inside is not None:
        raise UcapError(f"cannot write {out}: it is inside the dataset {inside}; choose a path outside it")
    return out


def check_not_inside(out: Path, inputs: dict[str, str | None]) -> None:
    """Refuse an ``--out`` that is one of the inputs (flag -> path) or inside one: the run would write into it."""
    for flag, path in inputs.items():
        if path and (Path(out).resolve() == Path(path).resolve() or Path(path).resolve() in Path(out).resolve().parents):
            raise UcapError(f"--out {out} is inside {flag} {path}; choose a directory outside it")


def check_file_output(out: str | Path, force: bool, same_kind: Callable[[Path], bool], what: str) -> Path:
    """:func:`check_output` for a file ``out``: a new one, or with ``force`` an existing ``what`` that
    ``same_kind`` recognises; never a directory or a file of the user's (replaced silently)."""
    out = check_output(out)
    if out.is_dir():
        raise UcapError(f"--out {out} is a directory; name a file (e.g. {out / ('out' + out.suffix)})")
    if out.exists():
        if not force:
            raise UcapError(f"--out {out} exists; pass --force to replace it")
        if not same_kind(out):
            raise UcapError(f"--out {out} is not a {what}; --force replaces only a {what}: choose another --out")
    return out


def starts_with(magic: bytes) -> Callable[[Path], bool]:
    """Whether a file begins with ``magic`` (a PNG's or GIF's signature)."""
    def check(path: Path) -> bool:
        try:
            with open(path, "rb") as f:
                return f.read(len(magic)) == magic
        except OSError:
            return False
    return check


def lock_path(out: str | Path) -> Path:
    out = Path(os.path.abspath(out))
    return out.with_name(out.name + ".lock")


def _read(path: Path) -> dict | None:
    """The lock's record; ``{}`` while it is being written (or unreadable); None when there is no lock."""
    try:
        text = path.read_text()
    except FileNotFoundError:
        return None
    except OSError:
        return {}
    try:
        record = json.loads(text)
    except ValueError:
        return {}
    return record if isinstance(record, dict) else {}


def _running(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    try:  # a killed child that nobody reaped yet is a zombie: gone all the same
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return True


def _stale(record: dict) -> bool:
    """Held by a process of this host that no longer runs (a lock of another host is never stale)."""
    return bool(record) and record.get("host") == socket.gethostname() and isinstance(record.get("pid"), int) \
        and not _running(record["pid"])


def _refusal(out: Path, path: Path, record: dict) -> UcapError:
    who = (f"pid {record.get('pid')} on {record.get('host')}, since {record.get('since')}" if record
           else "a process that is still creating the lock")
    return UcapError(f"{out} is being written by another ucap process ({who}); wait for it to finish, or remove "
                     f"{path} if that process is gone")


def _take_over(path: Path, out: Path, record: dict) -> None:
    """Remove the stale lock ``record`` at ``path``; a marker file lets only one process do it, so a lock
    that another process has just taken over is never removed."""
    marker = path.with_name(path.name + ".takeover")
    try:
        fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    except FileExistsError:
        try:
            if time.time() - marker.stat().st_mtime > _ABANDONED_TAKEOVER_S:
                marker.unlink()
        except FileNotFoundError:
            pass
        return
    try:
        if _read(path) == record:
            path.unlink()
            print(f"ucap: note: {out}: took over the lock of pid {record['pid']} on {record['host']}, which is no "
                  "longer running (interrupted?)", file=sys.stderr)
    finally:
        os.close(fd)
        marker.unlink()


def _acquire(out: Path, path: Path) -> str:
    record = {"pid": os.getpid(), "host": socket.gethostname(), "since": time.strftime("%Y-%m-%d %H:%M:%S"),
              "token": uuid.uuid4().hex, "command": " ".join(sys.argv)}
    for _ in range(5):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            held = _read(path)
            if held is not None and not _stale(held):
                raise _refusal(out, path, held) from None
            if held is not None:
                _take_over(path, out, held)
            time.sleep(0.05)
            continue
        with os.fdopen(fd, "w") as f:
            json.dump(record, f)
        return record["token"]
    raise _refusal(out, path, _read(path) or {})


@contextmanager
def output_lock(out: str | Path) -> Iterator[Path]:
    """Hold the exclusive lock of output ``out`` (a dataset or run directory) for the ``with`` block.

    Creates ``out``'s parent directories. Raises :class:`UcapError` when ``out`` cannot be written or
    another live process holds the lock.
    """
    out = check_output(out)
    path = lock_path(out)
    held = _held.__dict__.setdefault("depth", {})
    if path in held:  # this thread holds it already
        held[path] += 1
        try:
            yield out
        finally:
            held[path] -= 1
        return
    out.parent.mkdir(parents=True, exist_ok=True)
    token = _acquire(out, path)
    held[path] = 1
    try:
        yield out
    finally:
        del held[path]
        if (_read(path) or {}).get("token") == token:
            path.unlink()


def refuse_if_locked(out: str | Path) -> None:
    """Fail now, before any long setup, when a live process holds ``out``'s lock."""
    path = lock_path(out)
    if path in _held.__dict__.get("depth", {}):
        return
    held = _read(path)
    if held is not None and not _stale(held):
        raise _refusal(Path(os.path.abspath(out)), path, held)
