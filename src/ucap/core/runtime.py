"""Where models run and how their files are read: devices, precision, checkpoint files, a run's record.

Training and inference both need these (a checkpoint written by one is loaded by the other), so they sit
below both: :func:`load_checkpoint` never executes code from a file and checks its tensors' digest,
:func:`autocast_dtype` picks bf16 only where the hardware runs it fast.
"""

from __future__ import annotations

import json
import os
import re
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from ucap.core.embodiments import register_definitions
from ucap.core.errors import UcapError

if TYPE_CHECKING:
    pass


#: The help of every ``--device`` and ``--precision`` (training and inference alike).
DEVICE_HELP = "auto (cuda when available), cpu, cuda or cuda:N"
PRECISION_HELP = "auto: bf16 autocast where the CPU/GPU runs it fast, else fp32"


def resolve_device(name: str) -> torch.device:
    """``auto`` is cuda when a GPU is visible, else cpu; a GPU that is not there is one clear error."""
    if not re.fullmatch(r"auto|cpu|cuda(:\d+)?", name):
        raise UcapError(f"unknown device {name!r}; use auto, cpu, cuda or cuda:N")
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    device = torch.device(name)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            build = "a CPU build of torch" if torch.version.cuda is None else f"torch for CUDA {torch.version.cuda}"
            raise UcapError(f"--device {name} was requested but no CUDA GPU is available ({build})")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise UcapError(f"--device {name}: only {torch.cuda.device_count()} CUDA GPU(s) are visible")
    return device


def cpu_has_fast_bf16() -> bool:
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


#: Network precision: ``auto`` = bf16 autocast where the hardware runs it fast, else fp32.
PRECISIONS = ("auto", "bf16", "fp32")


def autocast_dtype(precision: str, device: torch.device) -> torch.dtype | None:
    """bf16 where the hardware runs it fast (AMX / AVX512-BF16 CPUs, recent GPUs), else fp32."""
    if precision not in PRECISIONS:
        raise UcapError(f"unknown precision {precision!r}; use {', '.join(PRECISIONS)}")
    if precision == "fp32":
        return None
    if device.type == "cuda":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else None
    if precision == "bf16" or cpu_has_fast_bf16():
        return torch.bfloat16
    return None


#: The checkpoint key holding :func:`tensor_digest` of its tensors (checked in files from before
#: :data:`CONTENT_KEY`), and the key holding the digest of all it holds: tensors, level, missions, configs,
#: embodiments. A checkpoint written with the latter carries :data:`ucap.core.digests.SEALED` too.
DIGEST_KEY = "tensor_sha256"
CONTENT_KEY = "sha256"
#: Checkpoints without a digest that this process has already warned about.
_UNVERIFIED: set[Path] = set()


def tensor_digest(payload, everything: bool = False) -> str:
    """SHA-256 over every tensor of ``payload`` (at any depth, in key order): name, dtype, shape and bytes, so
    that flipped, swapped or re-typed weights never load as if saved; with ``everything``, over every other
    value too (strings, numbers, lists: the level, missions and configs a checkpoint records)."""
    import hashlib

    digest = hashlib.sha256()

    def visit(name: str, value) -> None:
        if isinstance(value, torch.Tensor):
            t = value.detach().cpu().contiguous()
            digest.update(f"{name}:{t.dtype}:{tuple(t.shape)}\n".encode())
            digest.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
        elif isinstance(value, dict):
            for key in sorted(value, key=str):
                if key not in (DIGEST_KEY, CONTENT_KEY):
                    visit(f"{name}/{key}", value[key])
        elif isinstance(value, (list, tuple)):
            for k, item in enumerate(value):
                visit(f"{name}/{k}", item)
        elif everything:
            digest.update(f"{name}={type(value).__name__}:{value!r}\n".encode())

    visit("", payload)
    return digest.hexdigest()


def save_checkpoint(path: Path, payload: dict) -> None:
    """Write ``payload`` with its digests, atomically (a kill leaves the old file or the new; a failed write,
    a full disk, leaves no ``.tmp``)."""
    from ucap.core.digests import SEALED

    tmp = path.with_name(path.name + ".tmp")
    payload = {k: v for k, v in payload.items() if k not in (DIGEST_KEY, CONTENT_KEY)}
    payload[SEALED] = True
    try:
        torch.save({**payload, DIGEST_KEY: tensor_digest(payload),
                    CONTENT_KEY: tensor_digest(payload, everything=True)}, tmp)
        os.replace(tmp, path)
    except RuntimeError as error:  # torch's writer turns a short write (a full disk, ulimit -f) into this
        raise UcapError(f"cannot write {path} (is the disk full?): {str(error).splitlines()[0][:160]}") from None
    finally:
        tmp.unlink(missing_ok=True)


def _check_digest(path: Path, payload: dict) -> None:
    """All the checkpoint holds must be what was saved. One from before digests (no :data:`DIGEST_KEY`) or
    from before content digests (tensors only) loads with a note, once per file: nothing can check the rest,
    except the pretrained set's manifest (checked, so no note). A sealed file without its digest is refused."""
    from ucap.core.digests import SEALED
    from ucap.core.pretrained import ROOT

    def corrupted(what: str) -> UcapError:
        return UcapError(f"{path} is corrupted: its {what} do not match the checksum saved with them; use another "
                         "copy or retrain it")

    if CONTENT_KEY in payload:
        if DIGEST_KEY in payload and payload[DIGEST_KEY] != tensor_digest(payload):
            raise corrupted("tensors")
        if payload[CONTENT_KEY] != tensor_digest(payload, everything=True):
            raise corrupted("level, missions or configs (not its tensors)")
        return
    if payload.get(SEALED) is not None:
        raise UcapError(f"{path} is corrupted: its checksum ({CONTENT_KEY}) is missing; use another copy or "
                        "retrain it")
    if DIGEST_KEY in payload and payload[DIGEST_KEY] != tensor_digest(payload):
        raise corrupted("tensors")
    resolved = path.resolve()
    if ROOT.resolve() not in resolved.parents and resolved not in _UNVERIFIED:
        _UNVERIFIED.add(resolved)
        what = "tensor checksums" if DIGEST_KEY not in payload else "checksums of its level, missions and configs"
        print(f"ucap: note: {path} predates {what}; they cannot be verified", file=sys.stderr)


CHECKPOINT_VERSION = 1


def run_budget(out: str | Path, kind: str) -> dict:
    """What a finished run cost: steps, samples seen, CPU-minutes (every thread), the step of its best
    validation checkpoint (below ``steps``: the validation loss had reached a plateau), and the
    CPU-minutes at each step snapshot (file name -> minutes)."""
    out = Path(out)
    last, best = load_checkpoint(out / "last.pt", kind), load_checkpoint(out / "best.pt", kind)
    steps, batch = int(last["step"]), json.loads(last["train_config"])["batch_size"]
    minutes = lambda ckpt: round(float(ckpt.get("cpu_seconds", float("nan"))) / 60, 5)  # noqa: E731
    snapshots = {path.name: minutes(load_checkpoint(path, kind)) for path in sorted(out.glob("snapshot-step*.pt"))}
    return {"steps": steps, "samples": steps * batch, "best_step": int(best["step"]), "cpu_minutes": minutes(last),
            "snapshots": snapshots}


def load_checkpoint(path: str | Path, kind: str) -> dict:
    """Load a checkpoint of ``kind`` (e.g. ``ucap-planner``) without executing code from it.

    ``torch.load(weights_only=True)`` only rebuilds tensors and plain Python
    containers, so a checkpoint from someone else cannot run code. Anything
    wrong with the file is one clear :class:`UcapError`.
    """
    path = Path(path)
    if not path.exists():
        raise UcapError(f"no checkpoint at {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # truncated zip, bad pickle, disallowed global...
        raise UcapError(f"{path} is not a readable ucap checkpoint ({type(error).__name__})") from None
    if not isinstance(payload, dict) or payload.get("format") != kind:
        found = payload.get("format") if isinstance(payload, dict) else None
        raise UcapError(f"{path} is not a {kind} checkpoint" + (f" (it is a {found} checkpoint)" if found else ""))
    if payload.get("version") != CHECKPOINT_VERSION:
        raise UcapError(f"{path} has checkpoint version {payload.get('version')}, expected {CHECKPOINT_VERSION}")
    _check_digest(path, payload)
    try:  # the agents the model was trained on, so that a process that never defined them can use it
        register_definitions(payload.get("embodiments", ()))
    except UcapError as error:
        raise UcapError(f"{path}: {error}") from None
    return payload


def read_run_config(out: Path) -> dict:
    """``out/config.json`` ({} when there is none); an unreadable one is an error, so that resuming never
    replaces a record it could not read."""
    path = out / "config.json"
    if not path.exists():
        return {}
    try:
        saved = json.loads(path.read_text())
    except (OSError, ValueError) as error:
        raise UcapError(f"{path} cannot be read ({type(error).__name__}); restore it, or move the run away and "
                        "start a new one") from None
    if not isinstance(saved, dict):
        raise UcapError(f"{path} is not a run's config (a JSON object); restore it, or move the run away")
    return saved


# --- the loop -------------------------------------------------------------------------------


# --- opening a run: its data, its episodes, its directory --------------------------------------


def load_weights(model: torch.nn.Module, weights: dict, source, what: str, strict: bool = True) -> torch.nn.Module:
    """``model.load_state_dict(weights)`` with one clear error when they do not fit the model's config
    (another size, variant or version), instead of torch's RuntimeError."""
    try:
        result = model.load_state_dict(weights, strict=strict)
    except RuntimeError as error:
        raise UcapError(f"{source}: the weights do not fit the {what} ({error})") from None
    if result.unexpected_keys:  # strict=False still refuses weights the model has no place for
        raise UcapError(f"{source}: the weights do not fit the {what} ({result.unexpected_keys[:3]})")
    return model
