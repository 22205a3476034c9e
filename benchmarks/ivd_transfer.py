"""How well IVDs label agents' transitions: accuracy and cross-entropy on every transition of datasets.

    python benchmarks/ivd_transfer.py --ivd runs/ivd-universal --data DATA/left_right-val.zarr DATA/all_diagonal-val.zarr

``--ivd`` is any IVD location :func:`ucap.models.ivd.load_ivds` reads (one run, a
directory of per-agent runs, a universal IVD, ``pretrained:<name>``). Each
agent of each dataset is labelled by its own IVD, or by the universal IVD
masked to its actions: for an agent the IVD never saw, zero-shot.
"""

from __future__ import annotations

import argparse

import numpy as np

from ucap.core.embodiments import get_embodiment
from ucap.data import open_dataset
from ucap.models.ivd import accuracy, load_ivds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ivd", required=True)
    parser.add_argument("--data", nargs="+", required=True, help="datasets whose transitions to label")
    args = parser.parse_args()
    ivds = load_ivds(args.ivd)
    print("| agent | transitions | accuracy | cross-entropy |\n|---|---|---|---|")
    for path in args.data:
        ds = open_dataset(path)
        for agent in sorted(set(ds.agents.tolist())):
            episodes = np.flatnonzero(ds.agents == agent)
            acc, ce = accuracy(ivds[agent].net, ds, episodes)  # a universal net masks each sample to its agent
            print(f"| {get_embodiment(agent).name} | {int(ds.lengths[episodes].sum()):,} | {acc:.4f} | {ce:.4f} |")


if __name__ == "__main__":
    main()
