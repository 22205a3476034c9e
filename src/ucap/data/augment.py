"""Task-preserving augmentations of GoTo episodes: relabel colours and object types consistently.

A GoTo episode stays a correct expert episode when one permutation of the
colours (and one of the types ball, box and key) is applied to every object
of its grids and to its instruction: the layout, the walls, the agent, the
actions and the goal cell are unchanged, and an instruction that was unique
("the") stays unique. Each layout so becomes 720 (x 6) training layouts,
against the memorising that limits the IL policies at the quick data size.
Doors keep their type (they behave differently) but take part in colours.
"""

from __future__ import annotations

import re

import numpy as np
from minigrid.core.constants import COLOR_NAMES, COLOR_TO_IDX, OBJECT_TO_IDX

from ucap.core.errors import UcapError
from ucap.core.grid import BALL, BOX, DOOR, KEY, MAX_OBJECT

AUGMENTATIONS = ("none", "colors", "colors+types")
AUGMENT_HELP = ("task-preserving relabelling of each training sample: none; colors (one permutation of the 6 "
                "colours applied to the grid's objects and the instruction); colors+types (and of ball/box/key)")

_TYPES = ("key", "ball", "box")  # the types that swap (doors do not)
_MISSION = re.compile(r"go to (the|a) (\w+) (\w+)")
_COLOR_OF = np.array([COLOR_TO_IDX[c] for c in COLOR_NAMES])  # colour name index -> grid code


class TaskPermutation:
    """Apply one random relabelling per sample to grids ``(B, T, X, Y, 3)`` and their instructions."""

    def __init__(self, kind: str, missions: list[str]):
        if kind not in AUGMENTATIONS:
            raise UcapError(f"unknown augmentation {kind!r}; choose from {', '.join(AUGMENTATIONS)}")
        self.kind = kind
        parsed = [_MISSION.fullmatch(m) for m in missions]
        bad = [m for m, p in zip(missions, parsed) if p is None or p[2] not in COLOR_NAMES
               or p[3] not in (*_TYPES, "door")]
        if bad and kind != "none":
            raise UcapError(f"--augment {kind} relabels GoTo instructions ('go to the <colour> <type>'); "
                            f"the data has {bad[0]!r}")
        self.article = [p[1] for p in parsed] if kind != "none" else []
        self.color = np.array([COLOR_NAMES.index(p[2]) for p in parsed] if kind != "none" else [], dtype=int)
        self.type = [p[3] for p in parsed] if kind != "none" else []

    def vocabulary(self) -> list[str]:
        """Every instruction an augmented sample can carry (to embed them all once, up front)."""
        if self.kind == "none":
            return []
        types = lambda t: _TYPES if (self.kind == "colors+types" and t in _TYPES) else (t,)  # noqa: E731
        return sorted({f"go to {a} {c} {t2}" for a, t in zip(self.article, self.type)
                       for c in COLOR_NAMES for t2 in types(t)})

    def __call__(self, frames: np.ndarray, missions: np.ndarray, rng: np.random.Generator
                 ) -> tuple[np.ndarray, list[str]]:
        """Relabelled copies of ``frames`` and the instruction strings of mission ids ``missions``."""
        n = len(frames)
        colors = np.argsort(rng.random((n, len(COLOR_NAMES))), axis=1)  # sample b: colour i -> colors[b, i]
        code_map = np.zeros((n, 256), dtype=np.uint8)
        code_map[:] = np.arange(256, dtype=np.uint8)
        code_map[:, _COLOR_OF] = _COLOR_OF[colors]
        kinds = np.array([OBJECT_TO_IDX[t] for t in _TYPES])
        type_map = np.tile(np.arange(MAX_OBJECT + 1, dtype=np.uint8), (n, 1))
        swaps = np.tile(np.arange(len(_TYPES)), (n, 1))
        if self.kind == "colors+types":
            swaps = np.argsort(rng.random((n, len(_TYPES))), axis=1)
            type_map[:, kinds] = kinds[swaps]
        out = frames.copy()
        rows = np.arange(n).reshape((n,) + (1,) * (frames.ndim - 2))
        obj = frames[..., 0]
        is_object = np.isin(obj, (KEY, BALL, BOX, DOOR))
        out[..., 1] = np.where(is_object, code_map[rows, frames[..., 1]], frames[..., 1])
        out[..., 0] = type_map[rows, obj]
        words = []
        for b, m in enumerate(np.asarray(missions).tolist()):
            t = self.type[m]
            if t in _TYPES:
                t = _TYPES[swaps[b, _TYPES.index(t)]]
            words.append(f"go to {self.article[m]} {COLOR_NAMES[colors[b, self.color[m]]]} {t}")
        return out, words
