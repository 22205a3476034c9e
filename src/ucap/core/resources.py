"""What this machine has: the memory available now, and sizes written for people (``1.5 GB``)."""

from __future__ import annotations

from pathlib import Path


def available_memory() -> int | None:
    """Bytes of memory available now (Linux's MemAvailable; None where it cannot be read)."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def size(n: float) -> str:
    """``n`` bytes in decimal units, three significant digits."""
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if n < 1000:
            break
        n /= 1000
    return f"{n:.3g} {unit}"


#: Bytes of training state per parameter: fp32 weights, gradients, AdamW's two moments and the EMA copy.
TRAINING_BYTES_PER_PARAMETER = 20
#: The share of the available memory a model's training state may take: the rest is for activations, the
#: data and the process itself (a state just under the available memory passed the check, then swapped).
MODEL_MEMORY_SHARE = 0.8


def check_model_memory(make, hint: str) -> None:
    """Refuse a model whose training state would not fit in the memory available, before any is allocated:
    ``make()`` is built on torch's meta device, which holds no data (an oversized ``--channels`` was an
    allocation traceback, or minutes of swapping). ``hint`` says which options to lower."""
    import torch

    from ucap.core.errors import UcapError

    with torch.device("meta"):
        parameters = sum(p.numel() for p in make().parameters())
    need, free = TRAINING_BYTES_PER_PARAMETER * parameters, available_memory()
    if free is not None and need > MODEL_MEMORY_SHARE * free:
        raise UcapError(f"the model has {parameters:,} parameters: training it needs about {size(need)} of memory, "
                        f"more than {MODEL_MEMORY_SHARE:.0%} of the {size(free)} available; {hint}")
