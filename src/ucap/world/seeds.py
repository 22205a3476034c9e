"""Layout seeds and splits: no test or val layout can ever appear in a training set.

A split is a property of the *layout*, not of the seed: every layout (the
initial grid, agent pose and mission) is hashed, and the hash decides its
split once and for all (80% train, 10% val, 10% test). Two seeds that happen
to produce the same layout therefore always land in the same split, so the
splits are disjoint by content, whatever the seeds, agents or datasets.

Candidate seeds come from named streams (``"goto-distractor/dir8"``, ...)
derived by hashing ``(root seed, stream, block, index)``; datasets walk their
stream in order and keep the layouts of their split. The evaluation harness
uses :func:`split_seeds` on the shared ``"<level>/eval"`` stream, so every
method and every agent is scored on the same test layouts.
"""

from __future__ import annotations

import hashlib

import numpy as np

from ucap.core.errors import UcapError

SPLITS = ("train", "val", "test")
#: Split of a layout: its hash modulo 1000 falls in one of these ranges.
SPLIT_RANGES = {"train": (0, 800), "val": (800, 900), "test": (900, 1000)}


def check_split(split: str) -> str:
    if split not in SPLITS:
        raise UcapError(f"unknown split {split!r}; expected one of {', '.join(SPLITS)}")
    return split


def layout_hash(image: np.ndarray, mission: str) -> int:
    """A 63-bit content hash of a start state (grid with agent, and mission)."""
    digest = hashlib.blake2b(np.ascontiguousarray(image, dtype=np.uint8).tobytes(), digest_size=8,
                             person=b"ucap-layout")
    digest.update(mission.encode())
    return int.from_bytes(digest.digest(), "big") >> 1


def split_of(hash_value: int) -> str:
    bucket = hash_value % 1000
    for split, (lo, hi) in SPLIT_RANGES.items():
        if lo <= bucket < hi:
            return split
    raise AssertionError("unreachable")


def candidate_seed(root: int, stream: str, block: int, index: int) -> int:
    """The ``index``-th candidate layout seed of ``block`` in a named stream (63-bit)."""
    key = f"{root}/{stream}/{block}/{index}".encode()
    return int.from_bytes(hashlib.blake2b(key, digest_size=8, person=b"ucap-seed").digest(), "big") >> 1


def split_seeds(level, split: str, count: int, root: int = 0, stream: str | None = None) -> list[int]:
    """The first ``count`` seeds of a stream whose layouts belong to ``split``.

    Default stream: ``"<level>/eval"``, shared by every method and agent.
    """
    from ucap.world.envs import get_level, make_env

    spec = get_level(level)
    check_split(split)
    stream = stream or f"{spec.name}/eval"
    env = make_env(spec)
    seeds, index = [], 0
    while len(seeds) < count:
        seed = candidate_seed(root, stream, 0, index)
        index += 1
        obs, _ = env.reset(seed=seed)
        if split_of(layout_hash(obs["image"], obs["mission"])) == split:
            seeds.append(seed)
    return seeds
