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
