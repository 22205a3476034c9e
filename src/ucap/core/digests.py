"""One digest per file, covering all it holds: the JSON files ucap writes (reports, ``dynamics.json``,
``shard.json``, stage records) carry a SHA-256 of the rest of their content, checked by every read.

A file sealed by this version carries :data:`SEALED` (inside the digest) beside its digest, so a file whose
digest was deleted is refused, not taken for one from before digests; such an older file (neither key)
is read with one note per file, as checkpoints are (:func:`ucap.core.runtime.load_checkpoint`).
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

from ucap.core.errors import UcapError

#: The key of a JSON file's digest, and the key that says the file was written with one.
DIGEST = "sha256"
SEALED = "sealed"
#: Files read without a digest that this process has noted already.
_NOTED: set[str] = set()


def json_digest(record: dict, exclude=(DIGEST,)) -> str:
    """SHA-256 of ``record`` without the keys ``exclude``, in a canonical JSON form."""
    kept = {k: v for k, v in record.items() if k not in exclude}
    return hashlib.sha256(json.dumps(kept, sort_keys=True, default=str).encode()).hexdigest()


def seal(record: dict, key: str = DIGEST) -> dict:
    """``record`` with :data:`SEALED` and its digest under ``key``."""
    sealed = json.loads(json.dumps({k: v for k, v in record.items() if k != key}, default=str))  # as it is read
    sealed[SEALED] = True
    sealed[key] = json_digest(sealed, exclude=(key,))
    return sealed


def check_sealed(record: dict, source, key: str = DIGEST, exclude=(), what: str = "content") -> bool:
    """Refuse ``record`` (read from ``source``) when its digest under ``key`` does not match, or is missing from
    a sealed file; True when verified, False for a file from before digests (see :func:`note_unverified`)."""
    if key in record:
        if record[key] != json_digest(record, exclude=(key, *exclude)):
            raise UcapError(f"{source} is corrupted: its {what} does not match its checksum ({key}); restore it or "
                            "make it again")
        return True
    if record.get(SEALED) is not None:
        raise UcapError(f"{source} is corrupted: its checksum ({key}) is missing; restore it or make it again")
    return False


def note_unverified(source, what: str = "content") -> None:
    """One note per file for a file from before digests: nothing can check it."""
    from ucap.core.pretrained import ROOT  # the pretrained set: checked by its manifest instead

    resolved = Path(source).resolve()
    name = str(resolved)
    if name not in _NOTED and ROOT.resolve() not in resolved.parents:
        _NOTED.add(name)
        print(f"ucap: note: {source} predates checksums; its {what} cannot be verified", file=sys.stderr)


def read_sealed_json(path: Path, what: str, checked_content: str = "content", note: bool = True) -> dict:
    """The JSON object of ``path``, a ucap ``what`` (a dict), its digest checked: one error line for a missing,
    unreadable, non-object or edited file; a file from before digests is read with one note (``note``: left
    to the caller, after its own checks)."""
    try:
        record = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise UcapError(f"no {what} at {path}") from None
    except (OSError, UnicodeDecodeError, ValueError) as error:
        raise UcapError(f"{path} is not readable as a {what} ({type(error).__name__})") from None
    if not isinstance(record, dict):
        raise UcapError(f"{path} is not a {what} (a JSON object)")
    if not check_sealed(record, path, what=checked_content) and note:
        note_unverified(path, checked_content)
    return record


def write_json_atomic(path: Path, record: dict, indent: int | None = 1) -> Path:
    """``record``, sealed, into ``path`` through ``path.tmp`` (removed when writing fails: a full disk
    leaves nothing behind)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(json.dumps(seal(record), indent=indent, default=str))
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)
    return path
