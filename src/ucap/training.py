"""What every ucap training loop shares: devices, precision, DDP, checkpoints, logs, schedules.

The planner, the IVDs and the imitation-learning baselines all train through
these, so they log, checkpoint, resume and fail in the same way.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.distributed as dist

from ucap.errors import UcapError


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise UcapError("--device cuda was requested but no CUDA GPU is available")
    return torch.device(name)


def cpu_has_fast_bf16() -> bool:
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


def autocast_dtype(precision: str, device: torch.device) -> torch.dtype | None:
    """bf16 where the hardware runs it fast (AMX / AVX512-BF16 CPUs, recent GPUs), else fp32."""
    if precision == "fp32":
        return None
    if precision not in ("auto", "bf16"):
        raise UcapError(f"unknown precision {precision!r}; use auto, bf16 or fp32")
    if device.type == "cuda":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else None
    if precision == "bf16" or cpu_has_fast_bf16():
        return torch.bfloat16
    return None


@dataclass
class Dist:
    rank: int = 0
    world: int = 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device: torch.device) -> Dist:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return Dist(dist.get_rank(), dist.get_world_size())


def save_checkpoint(path: Path, payload: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)


CHECKPOINT_VERSION = 1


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
    return payload


def lr_factor(step: int, steps: int, warmup: int, schedule: str) -> float:
    """Linear warm-up, then cosine decay to 5% (or constant)."""
    if warmup and step < warmup:
        return (step + 1) / warmup
    if schedule == "cosine":
        progress = (step - warmup) / max(1, steps - warmup)
        return 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))
    return 1.0


class Logger:
    """JSONL and TensorBoard logs (rank 0 only)."""

    def __init__(self, out: Path, enabled: bool):
        self.enabled, self.jsonl, self.tb = enabled, None, None
        if not enabled:
            return
        self.jsonl = open(out / "log.jsonl", "a")
        try:
            from torch.utils.tensorboard import SummaryWriter
            self.tb = SummaryWriter(str(out / "tb"))
        except ImportError:  # tensorboard not installed: JSONL only
            self.tb = None

    def log(self, record: dict) -> None:
        if not self.enabled:
            return
        self.jsonl.write(json.dumps(record) + "\n")
        self.jsonl.flush()
        if self.tb is not None:
            for key, value in record.items():
                if key != "step":
                    self.tb.add_scalar(key, value, record["step"])

    def close(self) -> None:
        if self.jsonl:
            self.jsonl.close()
        if self.tb is not None:
            self.tb.close()
