"""Pretrained models shipped inside the package, named ``pretrained:<name>``.

``pretrained:goto-distractor`` is a planner, a directory of IVDs, an IL
policy and a learned dynamics model, so every loader that takes one of those
paths (:meth:`ucap.act.planner.Planner.load`, :func:`ucap.models.ivd.load_ivds`,
:meth:`ucap.models.ivd.IVD.load`, :meth:`ucap.models.il.Policy.load`,
:meth:`ucap.models.dynamics.LearnedDynamics.load`) calls :func:`resolve` first and
reads the shipped files like a run directory.

Each set is a directory ``<name>/`` beside this file holding ``planner/best.pt``,
``ivd/<agent>/best.pt``, ``policy/best.pt`` (the EMA sampling weights of the
runs' ``best.pt`` in fp16, with the metadata the loaders read),
``dynamics/dynamics.json`` and
``manifest.json`` (how they were built and every file's SHA-256, checked on
every load, so a corrupted or edited file never loads silently). They are
built by ``python -m ucap.pretrained build`` (:mod:`ucap.experiments.pretrained`).

No torch here: the loaders import this module, and so may ``import ucap``.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from ucap.core.errors import UcapError

PREFIX = "pretrained:"
ROOT = Path(__file__).resolve().parents[1] / "pretrained"  # the shipped files live in ucap/pretrained/
#: What each loader asks for -> the part of a pretrained set it reads.
KINDS = {"planner": "planner", "ivd": "ivd", "policy": "policy", "dynamics": "dynamics"}
MANIFEST = "manifest.json"


def available() -> list[str]:
    """The names of the shipped sets."""
    return sorted(p.parent.name for p in ROOT.glob(f"*/{MANIFEST}"))


def is_pretrained(path) -> bool:
    return isinstance(path, str) and path.startswith(PREFIX)


def manifest(name: str) -> dict:
    """The manifest of the set ``name`` (an unknown name is a :class:`UcapError`)."""
    file = ROOT / name / MANIFEST
    if not name or "/" in name or not file.is_file():
        known = ", ".join(PREFIX + n for n in available()) or "none (build them: python -m ucap.pretrained build)"
        raise UcapError(f"unknown pretrained model {PREFIX + name!r}; shipped: {known}")
    try:
        record = json.loads(file.read_text())
    except (OSError, ValueError) as error:
        raise UcapError(f"{PREFIX + name}: {MANIFEST} cannot be read ({type(error).__name__}); reinstall ucap") from None
    files = record.get("files") if isinstance(record, dict) else None
    if not isinstance(files, dict) or not all(isinstance(e, dict) and isinstance(e.get("sha256"), str)
                                              for e in files.values()):
        raise UcapError(f"{PREFIX + name}: {MANIFEST} is damaged (no table of files and their sha256); "
                        "reinstall ucap")
    return record


def sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def verify(name: str, part: str | None = None) -> Path:
    """Check the SHA-256 of every file of ``name`` (under ``part/`` only, if given); the set's directory."""
    root = ROOT / name
    files = manifest(name)["files"]
    chosen = {f: e for f, e in files.items() if part is None or f.startswith(part + "/")}
    if not chosen:
        raise UcapError(f"{PREFIX + name} has no {part} model")
    for file, entry in chosen.items():
        path = root / file
        if not path.is_file():
            raise UcapError(f"{PREFIX + name}: {file} is missing (reinstall ucap)")
        if sha256(path) != entry["sha256"]:
            raise UcapError(f"{PREFIX + name}: {file} does not match its SHA-256 in {MANIFEST} "
                            "(a corrupted or modified file; reinstall ucap or rebuild the set)")
    return root


def resolve(path, kind: str):
    """``pretrained:<name>`` -> the checked directory of its ``kind`` model (``planner``, ``ivd`` or
    ``policy``, ``dynamics``); any other path is returned unchanged."""
    if isinstance(path, Path) or not is_pretrained(path):
        return path
    if kind not in KINDS:
        raise ValueError(kind)
    name = path[len(PREFIX):]
    return verify(name, KINDS[kind]) / KINDS[kind]
