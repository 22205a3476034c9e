"""Training windows streamed from disk with bounded memory.

A window is ``window`` consecutive frames of one episode starting at a
uniformly drawn step ``t`` in ``0 .. T-1`` (so it holds at least one real
transition); past the episode's end the last frame is repeated (as in the
authors' code)::

    episode frames   x0   x1   x2   x3   x4          (T = 4 actions)
    actions             a0   a1   a2   a3
    window, t = 3              [x3   x4   x4   x4]   actions [a3, -1, -1]

Frame 0 of a window is the planner's clean condition; frames 1.. are its
targets; ``actions[k]`` labels the transition from frame ``k`` to ``k + 1``
(``-1`` for padding).

``history=K`` puts the ``K`` frames before ``t`` in front of the window (the
frame stack of a partial-view policy), all zeros before the episode's first
frame, their actions ``-1``: frame ``K`` is then step ``t``, labelled by
``actions[K]``.

Memory stays bounded whatever the dataset size: episodes are visited in
*groups* that share one storage chunk of frames, each group is read with a
single range read, and only ``buffer_groups`` groups are decoded at once. An
epoch draws one window per episode, in a shuffled order (groups shuffled,
windows shuffled within the buffer).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

import numpy as np

from ucap.data.store import Dataset


@dataclass
class _Group:
    source: int
    episodes: np.ndarray      # global episode indices, consecutive on disk
    frame_lo: int             # frame range of the group within its source
    frame_hi: int


def _groups(dataset: Dataset, episodes: np.ndarray) -> list[_Group]:
    """Cut the chosen episodes into groups of about one frames chunk each."""
    groups = []
    for k, source in enumerate(dataset.sources):
        chunk = source.group["frames"].chunks[0]
        mine = episodes[dataset.source_of[episodes] == k]
        if not len(mine):
            continue
        local = dataset.local_index[mine]
        order = np.argsort(local, kind="stable")
        mine, local = mine[order], local[order]
        starts = source.tables["episode_frame_start"][local]
        ends = starts + source.tables["episode_length"][local] + 1
        bucket = starts // chunk
        cuts = np.flatnonzero(np.diff(bucket)) + 1
        for idx in np.split(np.arange(len(mine)), cuts):
            groups.append(_Group(k, mine[idx], int(starts[idx[0]]), int(ends[idx[-1]])))
    return groups


class WindowLoader:
    """Iterate over batches of training windows, one epoch per ``iter()``.

    Each batch is a dict of numpy arrays: ``frames (B, history + window, W, H, 3) uint8``,
    ``directions (B, history + window)``, ``actions (B, history + window - 1)`` (``-1`` = padding),
    ``agent (B,)``, ``mission (B,)`` (index into ``dataset.missions``),
    ``episode (B,)`` and ``start (B,)``.
    """

    def __init__(self, dataset: Dataset, batch_size: int = 64, window: int = 4, seed: int = 0,
                 episodes: np.ndarray | None = None, buffer_groups: int = 4, drop_last: bool = True,
                 every_start: bool = False, history: int = 0):
        self.dataset, self.batch_size, self.window, self.history = dataset, batch_size, window, history
        self.every_start = every_start
        self.episodes = np.arange(dataset.num_episodes) if episodes is None else np.asarray(episodes)
        self.groups = _groups(dataset, self.episodes)
        self.buffer_groups, self.drop_last = buffer_groups, drop_last
        self.rng = np.random.default_rng(seed)

    def __len__(self) -> int:
        n = int(self.dataset.lengths[self.episodes].sum()) if self.every_start else len(self.episodes)
        return n // self.batch_size if self.drop_last else -(-n // self.batch_size)

    def _windows_of_group(self, group: _Group) -> dict:
        ds, source = self.dataset, self.dataset.sources[group.source]
        frames = source.read("frames", group.frame_lo, group.frame_hi)
        directions = source.read("directions", group.frame_lo, group.frame_hi)
        local = ds.local_index[group.episodes]
        first_local = int(local[0])
        action_lo = group.frame_lo - first_local  # episodes are consecutive: actions are too
        action_hi = group.frame_hi - int(local[-1]) - 1
        actions = source.read("actions", action_lo, action_hi).astype(np.int16)
        starts = source.tables["episode_frame_start"][local] - group.frame_lo
        lengths = source.tables["episode_length"][local].astype(np.int64)
        episodes = group.episodes
        if self.every_start:  # every step of every episode: all transitions, once per epoch
            t = np.concatenate([np.arange(n) for n in lengths])
            repeat = lengths
            local, starts, lengths, episodes = (np.repeat(v, repeat) for v in (local, starts, lengths, episodes))
        else:
            t = (self.rng.random(len(local)) * lengths).astype(np.int64)      # uniform in 0..T-1
        offsets = np.arange(-self.history, self.window)
        before = t[:, None] + offsets < 0                                       # history before the first frame
        step = np.clip(t[:, None] + offsets, 0, lengths[:, None])              # clip: repeat last frame
        frame_idx = starts[:, None] + step
        action_starts = starts - (local - first_local)
        valid = ((t[:, None] + offsets[:-1]) < lengths[:, None]) & ~before[:, :-1]
        action_idx = action_starts[:, None] + np.minimum(step[:, :-1], lengths[:, None] - 1)
        window_frames, window_dirs = frames[frame_idx], directions[frame_idx]
        if self.history:
            window_frames[before], window_dirs[before] = 0, 0
        return {
            "frames": window_frames, "directions": window_dirs,
            "actions": np.where(valid, actions[action_idx], -1),
            "agent": ds.agents[episodes], "mission": ds.mission_ids[episodes],
            "episode": episodes, "start": t,
        }

    def __iter__(self) -> Iterator[dict]:
        order = self.rng.permutation(len(self.groups))
        pending: list[dict] = []
        size = 0
        for k, gi in enumerate(order):
            pending.append(self._windows_of_group(self.groups[gi]))
            size += len(pending[-1]["episode"])
            last = k == len(order) - 1
            if len(pending) < self.buffer_groups and not last:
                continue
            buffer = {key: np.concatenate([p[key] for p in pending]) for key in pending[0]}
            perm = self.rng.permutation(size)
            n_full = size // self.batch_size
            for b in range(n_full):
                idx = perm[b * self.batch_size:(b + 1) * self.batch_size]
                yield {key: v[idx] for key, v in buffer.items()}
            rest = perm[n_full * self.batch_size:]
            pending = [{key: v[rest] for key, v in buffer.items()}] if len(rest) else []
            size = len(rest)
        if size and not self.drop_last:
            yield pending[0]


class FocusLoader:
    """Batches of :class:`WindowLoader` windows, ``fraction`` of each from the ``focus`` episodes and the
    rest from ``others``: an epoch is one pass over the focus episodes, the others cycle (replay).

    Finetuning on a new agent with replay of the data a model was trained on keeps what it knew; the
    fraction decides how fast the new agent is learned, whatever the sizes of the two sets.
    """

    def __init__(self, dataset: Dataset, batch_size: int, focus: np.ndarray, others: np.ndarray,
                 fraction: float, seed, **options):
        n = min(batch_size - 1, max(1, round(batch_size * fraction)))
        seed = list(np.atleast_1d(seed))
        self.focus = WindowLoader(dataset, n, episodes=focus, seed=[*seed, 0], **options)
        self.others = WindowLoader(dataset, batch_size - n, episodes=others, seed=[*seed, 1], **options)

    def __len__(self) -> int:
        return len(self.focus)

    def __iter__(self) -> Iterator[dict]:
        replay = iter(self.others)
        for batch in self.focus:
            try:
                extra = next(replay)
            except StopIteration:
                replay = iter(self.others)
                extra = next(replay)
            yield {key: np.concatenate([batch[key], extra[key]]) for key in batch}
