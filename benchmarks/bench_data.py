"""Dataset generation and reading speed.

    python benchmarks/bench_data.py generate [--repeats 3]     # episodes/s, 1 and 2 workers, per level
    python benchmarks/bench_data.py read PATH [--epochs 1]     # windows/s and peak RSS over a dataset or mix

Generation figures are medians over repeats of a fresh dataset each time
(standard agent, min length 4, the level's default block size, so the
2-worker run has several blocks to share). ``read`` runs in its own process
so that its peak resident memory is that of reading alone.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import tempfile
import time
from pathlib import Path

from ucap.data import GenerationConfig, generate, open_dataset
from ucap.data.windows import WindowLoader

SIZES = {"goto": 4000, "goto-distractor": 4000, "goto-distractor-large": 1000}


def bench_generate(repeats: int) -> None:
    for level, episodes in SIZES.items():
        row = {}
        for workers in (1, 2):
            rates = []
            for r in range(repeats):
                config = GenerationConfig(level, "standard", episodes, seed=r)
                with tempfile.TemporaryDirectory() as tmp:
                    start = time.perf_counter()
                    generate(config, Path(tmp) / "d.zarr", workers=workers)
                    rates.append(episodes / (time.perf_counter() - start))
            row[workers] = statistics.median(rates)
        print(f"{level:<22} generation: {row[1]:7.0f} episodes/s with 1 worker, {row[2]:7.0f} with 2 "
              f"(x{row[2] / row[1]:.2f}); {episodes} episodes, median of {repeats}")


def bench_read(path: str, epochs: int, batch_size: int) -> None:
    start = time.perf_counter()
    dataset = open_dataset(path)
    opened = time.perf_counter() - start
    loader = WindowLoader(dataset, batch_size=batch_size, seed=0)
    windows, start = 0, time.perf_counter()
    for _ in range(epochs):
        for batch in loader:
            windows += len(batch["episode"])
    elapsed = time.perf_counter() - start
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"{path}: {dataset.num_episodes:,} episodes, {dataset.num_frames:,} frames; opened in {opened:.1f} s; "
          f"{windows:,} windows of 4 frames in {elapsed:.1f} s = {windows / elapsed:,.0f} windows/s "
          f"(batch {batch_size}); peak RSS {peak_mb:,.0f} MB")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="what", required=True)
    g = sub.add_parser("generate")
    g.add_argument("--repeats", type=int, default=3)
    r = sub.add_parser("read")
    r.add_argument("path")
    r.add_argument("--epochs", type=int, default=1)
    r.add_argument("--batch-size", type=int, default=128)
    args = parser.parse_args()
    if args.what == "generate":
        bench_generate(args.repeats)
    else:
        bench_read(args.path, args.epochs, args.batch_size)


if __name__ == "__main__":
    main()
