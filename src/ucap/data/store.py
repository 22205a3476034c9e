"""The on-disk episode format: zarr v3 groups of flat, chunked, compressed arrays.

Why zarr: chunks are independent files, so a reader touches only the chunks
it needs (a 19x19 maze dataset never has to fit in RAM), any number of
processes can read concurrently with no file locks (data-loader workers, a
cluster), the same layout works on object stores through fsspec, and it is a
maintained pure-Python stack (zarr, numcodecs) with Blosc/zstd compression,
which shrinks the mostly static grids more than 20x.

Layout of a dataset ``NAME.zarr`` (``E`` episodes, ``F`` frames, ``A = F - E`` actions)::

    frames               (F, W, H, 3) uint8   full symbolic grids, episodes back to back (the agent's own
                                              views for a partial-view agent: attrs observation, frame_shape)
    directions           (F,)         uint8   agent direction of each frame
    actions              (A,)         uint8   primitive action ids (global, 0..18)
    rewards              (A,)         float32 reward of each step
    episode_frame_start  (E,)         int64   first frame of each episode
    episode_length       (E,)         int32   actions per episode (frames = length + 1)
    episode_agent        (E,)         int16   embodiment id (int64 when a user agent's id needs it)
    episode_mission      (E,)         int16   index into attrs["missions"]
    episode_level        (E,)         int16   index into attrs["levels"]
    episode_seed         (E,)         int64   layout seed (``env.reset(seed=...)``)
    episode_start_hash   (E,)         int64   content hash of the start state

Episode ``i`` has frames ``start .. start + length`` and actions
``start - i .. start - i + length``: action ``t`` leads from frame ``t`` to
``t + 1``. The group's attributes hold the format version, ``complete``
(written last, so a half-written dataset is never mistaken for a finished
one), the generating command and config, the embodiment table (opening a
dataset registers the agents of its episodes), the package version, per-array
SHA-256 checksums and a content hash.

A *mix* (``ucap data mix``) is a small group with ``kind = "mix"`` that lists
its source datasets (relative paths and content hashes) and the agent of each
episode; frames are not copied.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np
import zarr
from zarr.codecs import BloscCodec

from ucap.core import __version__
from ucap.core.digests import SEALED, note_unverified
from ucap.core.embodiments import DIR_VECTORS, embodiment_table, register_definitions
from ucap.core.errors import UcapError
from ucap.core.grid import AGENT
from ucap.core.locks import output_lock
from ucap.data.observed import check_one_observation, observation_of, require_full

FORMAT = "ucap-episodes"
FORMAT_VERSION = 1
STEP_ARRAYS = {"actions": np.uint8, "rewards": np.float32}
EPISODE_ARRAYS = {
    "episode_frame_start": np.int64,
    "episode_length": np.int32,
    "episode_agent": np.int16,
    "episode_mission": np.int16,
    "episode_level": np.int16,
    "episode_seed": np.int64,
    "episode_start_hash": np.int64,
}
ARRAY_NAMES = ("frames", "directions", *STEP_ARRAYS, *EPISODE_ARRAYS)
_COMPRESSOR = BloscCodec(cname="zstd", clevel=3, shuffle="bitshuffle")


#: The attribute holding :func:`attrs_digest` of all the others.
ATTRS_DIGEST = "attrs_sha256"


def attrs_digest(attrs: dict) -> str:
    """SHA-256 of a dataset's attributes (its level, grid, missions, checksum table, agents...), so that an
    edited attribute is found when the dataset is opened, as a changed array is by its checksum."""
    kept = {k: v for k, v in attrs.items() if k not in (ATTRS_DIGEST, "complete")}
    return hashlib.sha256(json.dumps(kept, sort_keys=True, default=str).encode()).hexdigest()


def _finish(group, attrs: dict) -> None:
    """Write ``attrs`` with their digest (and :data:`ucap.core.digests.SEALED`: a dataset without its digest is
    then refused), then ``complete`` (last: only now is the dataset finished)."""
    attrs = {**attrs, SEALED: True}
    group.attrs.update({**attrs, ATTRS_DIGEST: attrs_digest(attrs)})
    group.attrs["complete"] = True


def frames_per_chunk(width: int, height: int) -> int:
    """About 1 MB of raw frames per chunk."""
    return max(64, (1 << 20) // (width * height * 3))


def _atomic_replace_dir(tmp: Path, final: Path) -> None:
    check_replaceable(final)
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)


def check_replaceable(path: Path) -> None:
    """A dataset writer replaces only nothing, an empty directory or a ucap dataset: never the user's files."""
    if not path.exists() or (path.is_dir() and not any(path.iterdir())):
        return
    try:
        ours = path.is_dir() and json.loads((path / "zarr.json").read_text())["attributes"]["format"] == FORMAT
    except (OSError, ValueError, KeyError, TypeError):
        ours = False
    if not ours:
        raise UcapError(f"{path} exists and is not a ucap dataset; ucap never writes over other files: choose "
                        "another --out")


class DatasetWriter:
    """Writes a dataset of known size sequentially into ``PATH.tmp``, then renames it to ``PATH``.

    Until :meth:`close` the final path does not exist; after it, the dataset
    is complete with its checksums. A killed writer leaves only the temporary
    directory, which the next writer removes.
    """

    def __init__(self, path: str | Path, *, num_episodes: int, num_frames: int, grid: tuple[int, int],
                 attrs: dict, agents: Iterable[int] = ()):
        """``agents``: the ids of the episodes' agents; ids beyond int16 (user agents, named by a hash) make
        ``episode_agent`` int64, others keep the int16 column of every earlier dataset (the same bytes)."""
        self.path = Path(path)
        check_replaceable(self.path)
        self.tmp = self.path.with_name(self.path.name + ".tmp")
        if self.tmp.exists():
            shutil.rmtree(self.tmp)
        self.group = zarr.open_group(str(self.tmp), mode="w")
        width, height, _ = frame = tuple(attrs.get("frame_shape", (*grid, 3)))  # the agent's own observations
        num_actions = num_frames - num_episodes
        shapes = {"frames": ((num_frames, *frame), np.uint8, (frames_per_chunk(width, height), *frame)),
                  "directions": ((num_frames,), np.uint8, (1 << 18,))}
        shapes.update({k: ((num_actions,), t, (1 << 18,)) for k, t in STEP_ARRAYS.items()})
        wide = any(not -(1 << 15) <= int(a) < (1 << 15) for a in agents)
        shapes.update({k: ((num_episodes,), np.int64 if wide and k == "episode_agent" else t, (1 << 16,))
                       for k, t in EPISODE_ARRAYS.items()})
        self.arrays, self.offsets, self.hashers = {}, {}, {}
        for name, (shape, dtype, chunks) in shapes.items():
            chunks = tuple(max(1, min(c, s)) for c, s in zip(chunks, shape))
            self.arrays[name] = self.group.create_array(
                name, shape=shape, chunks=chunks, dtype=dtype, compressors=_COMPRESSOR,
                config={"write_empty_chunks": True})
            self.offsets[name] = 0
            self.hashers[name] = hashlib.sha256()
        self.attrs = dict(attrs)

    def append(self, name: str, values: np.ndarray) -> None:
        if name in EPISODE_ARRAYS and len(values):  # a value the column cannot hold is a bug, never wrapped
            given = np.asarray(values)
            if not np.array_equal(given.astype(self.arrays[name].dtype), given):
                raise AssertionError(f"{name}: values outside {self.arrays[name].dtype}")
        values = np.ascontiguousarray(values, dtype=self.arrays[name].dtype)
        start = self.offsets[name]
        if len(values):
            self.arrays[name][start:start + len(values)] = values
        self.offsets[name] = start + len(values)
        self.hashers[name].update(values.tobytes())

    def abort(self) -> None:
        """Remove the temporary directory (on an error while writing)."""
        shutil.rmtree(self.tmp, ignore_errors=True)

    def close(self) -> Path:
        for name, array in self.arrays.items():
            if self.offsets[name] != array.shape[0]:
                raise AssertionError(f"{name}: wrote {self.offsets[name]} of {array.shape[0]} rows")
        checksums = {name: h.hexdigest() for name, h in self.hashers.items()}
        content = hashlib.sha256(json.dumps(
            [checksums, self.attrs.get("missions"), self.attrs.get("levels")], sort_keys=True).encode())
        _finish(self.group, {
            **self.attrs,
            "format": FORMAT, "format_version": FORMAT_VERSION, "kind": "episodes",
            "ucap_version": __version__, "embodiments": json.loads(embodiment_table()),
            "checksums": checksums, "content_hash": content.hexdigest(),
        })
        _atomic_replace_dir(self.tmp, self.path)
        return self.path


def _open_group(path: Path):
    if not path.exists():
        partial = [p for p in (path.with_name(path.name + ".tmp"), path.with_name(path.name + ".parts"))
                   if p.exists()]
        hint = f" (an unfinished generation is at {partial[0]}; re-run the command to finish it)" if partial else ""
        raise UcapError(f"no dataset at {path}{hint}")
    try:
        group = zarr.open_group(str(path), mode="r")
        attrs = dict(group.attrs)
    except Exception as error:  # zarr raises many kinds of errors for a damaged store
        raise UcapError(f"{path} is not a readable ucap dataset ({type(error).__name__}: {error})") from None
    if attrs.get("format") != FORMAT:
        raise UcapError(f"{path} is not a ucap dataset (format {attrs.get('format')!r})")
    if attrs.get("format_version") != FORMAT_VERSION:
        raise UcapError(f"{path} has format version {attrs.get('format_version')}, this ucap reads "
                        f"version {FORMAT_VERSION}; regenerate it")
    if attrs.get("complete") is not True:
        raise UcapError(f"{path} is incomplete (its generation did not finish); re-run the command")
    if ATTRS_DIGEST in attrs and attrs[ATTRS_DIGEST] != attrs_digest(attrs):
        raise UcapError(f"{path} is corrupted: its attributes (zarr.json) do not match their checksum "
                        f"{ATTRS_DIGEST}; regenerate it")
    _check_fields(path, attrs, _FIELDS[attrs.get("kind")] if attrs.get("kind") in _FIELDS else {"kind": _is(str)})
    if ATTRS_DIGEST not in attrs:
        if attrs.get(SEALED) is not None:
            raise UcapError(f"{path} is corrupted: the checksum of its attributes ({ATTRS_DIGEST}) is missing from "
                            "its zarr.json; regenerate it")
        note_unverified(path, "attributes (zarr.json)")
    return group, attrs


def _is(*types):
    return lambda value: isinstance(value, types) and not isinstance(value, bool)


def _list_of(check):
    return lambda value: isinstance(value, list) and all(check(v) for v in value)


def _table_of(check):
    return lambda value: isinstance(value, dict) and all(isinstance(k, str) and check(v) for k, v in value.items())


_AGENT = lambda d: isinstance(d, dict) and _is(int)(d.get("id")) and _is(str)(d.get("name")) \
    and _list_of(_is(int))(d.get("actions"))  # noqa: E731
_SOURCE = lambda d: isinstance(d, dict) and _is(str)(d.get("path")) and _is(str)(d.get("content_hash"))  # noqa: E731
#: The attributes each kind of dataset must hold, and what each must be (else one clear error, not a KeyError).
_FIELDS = {
    "episodes": {"level": _is(str), "grid": lambda g: _list_of(_is(int))(g) and len(g) == 2,
                 "missions": _list_of(_is(str)), "num_episodes": _is(int), "num_frames": _is(int),
                 "checksums": _table_of(_is(str)), "content_hash": _is(str), "embodiments": _list_of(_AGENT)},
    "mix": {"level": _is(str), "sources": _list_of(_SOURCE), "num_episodes": _is(int), "content_hash": _is(str)},
}


def _check_fields(path: Path, attrs: dict, fields: dict) -> None:
    for name, check in fields.items():
        if name not in attrs:
            raise UcapError(f"{path} is damaged: attribute {name!r} is missing from its zarr.json; regenerate it")
        if not check(attrs[name]):
            raise UcapError(f"{path} is damaged: attribute {name!r} of its zarr.json is {attrs[name]!r:.60}, "
                            "not what ucap writes; regenerate it")


@dataclass
class _Source:
    """One stored episodes group and its episode table."""

    path: Path
    group: object
    attrs: dict
    tables: dict[str, np.ndarray]

    @classmethod
    def open(cls, path: Path, group, attrs) -> "_Source":
        tables = {}
        for name in EPISODE_ARRAYS:
            if name not in group:
                raise UcapError(f"{path} is truncated: array {name!r} is missing")
            try:
                tables[name] = group[name][:]
            except Exception as error:  # an undecodable chunk
                raise UcapError(f"{path} is corrupted: array {name!r} cannot be read "
                                f"({type(error).__name__})") from None
        source = cls(path, group, attrs, tables)
        source.check_structure()
        present = set(tables["episode_agent"].tolist())
        try:  # the dataset's own agents, so that a process that never defined them can read it
            register_definitions(e for e in attrs.get("embodiments", ()) if e["id"] in present)
        except UcapError as error:
            raise UcapError(f"{path}: {error}") from None
        return source

    def read(self, name: str, start: int, stop: int | None) -> np.ndarray:
        """Rows ``start:stop`` of array ``name``; an undecodable chunk is one clear error naming both."""
        try:
            return self.group[name][start:stop]
        except Exception as error:  # blosc, zarr or the file system: a damaged chunk
            raise UcapError(f"{self.path} is corrupted: array {name!r} cannot be read ({type(error).__name__}: "
                            f"{error}); regenerate it") from None

    def check_structure(self) -> None:
        """Cheap consistency checks: shapes agree and every chunk file exists."""
        g, t = self.group, self.tables
        n_eps, n_frames = self.attrs["num_episodes"], self.attrs["num_frames"]
        problems = []
        for name in ARRAY_NAMES:
            if name not in g:
                raise UcapError(f"{self.path} is truncated: array {name!r} is missing")
        if g["frames"].shape[0] != n_frames or len(t["episode_length"]) != n_eps:
            problems.append("array sizes disagree with the metadata")
        if n_eps and (t["episode_frame_start"][-1] + t["episode_length"][-1] + 1 != n_frames):
            problems.append("the episode index does not cover the frames")
        for name in ARRAY_NAMES:
            array = g[name]
            expected = int(np.prod([-(-s // c) for s, c in zip(array.shape, array.chunks)])) if array.size else 0
            chunk_dir = self.path / name / "c"
            found = sum(len(files) for _, _, files in os.walk(chunk_dir)) if chunk_dir.exists() else 0
            if found != expected:
                problems.append(f"array {name!r} has {found} of {expected} chunk files")
        if problems:
            raise UcapError(f"{self.path} is truncated or corrupted: {'; '.join(problems)}")

    def verify_checksums(self) -> list[str]:
        """Recompute every array's SHA-256 (reads the whole dataset once); returns the bad arrays, those
        without a checksum among them (an emptied or partial table proves nothing)."""
        table = self.attrs["checksums"]
        bad = [f"{name} (no checksum)" for name in ARRAY_NAMES if name not in table]
        for name, expected in table.items():
            if name not in ARRAY_NAMES:
                bad.append(f"{name} (not an array of the format)")
                continue
            array = self.group[name]
            h = hashlib.sha256()
            step = array.chunks[0] * 8
            try:
                for start in range(0, array.shape[0], step):
                    h.update(np.ascontiguousarray(array[start:start + step]).tobytes())
            except Exception:  # an undecodable chunk
                bad.append(name)
                continue
            if h.hexdigest() != expected:
                bad.append(name)
        return bad


class Dataset:
    """A dataset on disk (plain or mix), read lazily.

    Episode-level tables (a few bytes per episode) are in memory; frames,
    directions, actions and rewards stay on disk and are read by range.
    """

    def __init__(self, path: Path, attrs: dict, sources: list[_Source]):
        self.path, self.attrs, self.sources = path, attrs, sources
        levels = {s.attrs["level"] for s in sources}
        if len(levels) != 1:
            raise UcapError(f"{path} mixes levels {sorted(levels)}")
        self.level = levels.pop()
        self.observation = check_one_observation({str(s.path): observation_of(s.attrs) for s in sources})
        self.grid = tuple(sources[0].attrs["grid"])
        self.missions = sorted({m for s in sources for m in s.attrs["missions"]})
        mission_index = {m: i for i, m in enumerate(self.missions)}
        tables = {name: [] for name in EPISODE_ARRAYS}
        source_of, local_index = [], []
        for k, source in enumerate(sources):
            remap = np.array([mission_index[m] for m in source.attrs["missions"]], dtype=np.int16)
            for name in EPISODE_ARRAYS:
                column = source.tables[name]
                tables[name].append(remap[column] if name == "episode_mission" else column)
            source_of.append(np.full(len(source.tables["episode_length"]), k, dtype=np.int16))
            local_index.append(np.arange(len(source.tables["episode_length"]), dtype=np.int64))
        cat = {name: np.concatenate(cols) for name, cols in tables.items()}
        self.frame_start = cat["episode_frame_start"]
        self.lengths = cat["episode_length"]
        self.agents = cat["episode_agent"]
        self.mission_ids = cat["episode_mission"]
        self.seeds = cat["episode_seed"]
        self.start_hashes = cat["episode_start_hash"]
        self.source_of = np.concatenate(source_of)
        self.local_index = np.concatenate(local_index)

    @property
    def kind(self) -> str:
        return self.attrs["kind"]

    @property
    def num_episodes(self) -> int:
        return len(self.lengths)

    @property
    def num_frames(self) -> int:
        return int(self.lengths.sum()) + self.num_episodes

    @property
    def content_hash(self) -> str:
        return self.attrs["content_hash"]

    def __len__(self) -> int:
        return self.num_episodes

    def episode(self, i: int) -> dict:
        """One episode with all its fields (reads only its own frames)."""
        source = self.sources[self.source_of[i]]
        j = int(self.local_index[i])
        start, length = int(source.tables["episode_frame_start"][j]), int(source.tables["episode_length"][j])
        action_start = start - j
        return {
            "frames": source.read("frames", start, start + length + 1),
            "directions": source.read("directions", start, start + length + 1),
            "actions": source.read("actions", action_start, action_start + length),
            "rewards": source.read("rewards", action_start, action_start + length),
            "mission": self.missions[self.mission_ids[i]],
            "level": self.level,
            "agent": int(self.agents[i]),
            "seed": int(self.seeds[i]),
            "start_hash": int(self.start_hashes[i]),
        }

    def final_front_cells(self, block: int = 1 << 20) -> np.ndarray:
        """``(num_episodes,)`` flat index ``x * height + y`` of the cell the agent faces in each
        episode's last frame: the object an expert GoTo episode went to (-1 where it is off the grid).

        Reads the frames once, sequentially, in blocks of ``block`` frames.
        """
        require_full(self.observation, "the grounding stage (the cell each episode went to)",
                     "; train with --goal-loss 0")
        width, height = self.grid
        out = []
        for source in self.sources:
            starts = source.tables["episode_frame_start"].astype(np.int64)
            last = starts + source.tables["episode_length"].astype(np.int64)
            num_frames, dirs = source.group["frames"].shape[0], source.read("directions", 0, None)
            cells = np.empty(len(last), dtype=np.int64)
            for lo in range(0, int(num_frames), block):
                hit = np.flatnonzero((last >= lo) & (last < lo + block))
                if len(hit) == 0:
                    continue
                chunk = source.read("frames", lo, min(lo + block, num_frames))
                agent = chunk[last[hit] - lo, ..., 0] == AGENT
                flat = agent.reshape(len(hit), -1).argmax(1)
                x, y = flat // height, flat % height
                dx, dy = np.array(DIR_VECTORS)[dirs[last[hit]] % 4].T
                fx, fy = x + dx, y + dy
                inside = (fx >= 0) & (fx < width) & (fy >= 0) & (fy < height)
                cells[hit] = np.where(inside, fx * height + fy, -1)
            out.append(cells)
        return np.concatenate(out)

    def verify(self) -> list[str]:
        """Full check of every source's checksums; returns problems (empty when intact)."""
        problems = []
        for source in self.sources:
            bad = source.verify_checksums()
            if bad:
                problems.append(f"{source.path}: checksum mismatch in {', '.join(bad)}")
        return problems

    def summary(self, verify: bool = True) -> dict:
        """What ``ucap data info`` reports."""
        from ucap.core.embodiments import get_embodiment

        counts: dict[str, int] = {}
        for agent_id, n in zip(*np.unique(self.agents, return_counts=True)):
            counts[get_embodiment(int(agent_id)).name] = int(n)
        problems = self.verify() if verify else None
        return {
            "path": str(self.path), "kind": self.kind, "level": self.level, "grid": list(self.grid),
            "observation": self.observation,
            "split": self.attrs.get("split"), "episodes": self.num_episodes, "frames": self.num_frames,
            "agents": counts,
            "mean_length": float(self.lengths.mean()) if self.num_episodes else 0.0,
            "max_length": int(self.lengths.max()) if self.num_episodes else 0,
            "unique_start_states": int(len(np.unique(self.start_hashes))),
            "seed_range": [int(self.seeds.min()), int(self.seeds.max())] if self.num_episodes else None,
            "missions": len(self.missions),
            "sources": [str(s.path) for s in self.sources] if self.kind == "mix" else None,
            "format_version": self.attrs["format_version"], "ucap_version": self.attrs.get("ucap_version"),
            "content_hash": self.content_hash,
            "checksums": "not checked" if problems is None else ("ok" if not problems else problems),
        }


def layout_splits(ds: Dataset) -> dict[str, int]:
    """How many of ``ds``'s episodes start on a layout of each split: the split a layout's content hash
    decides (:func:`ucap.world.seeds.split_of`), whatever its attributes say."""
    from ucap.world.seeds import SPLIT_RANGES

    buckets = ds.start_hashes % 1000
    return {split: int(((buckets >= lo) & (buckets < hi)).sum()) for split, (lo, hi) in SPLIT_RANGES.items()}


def check_training_split(ds: Dataset, flag: str = "--data") -> None:
    """Training and validation read no test layout: a dataset (or mix) holding one is refused."""
    test = layout_splits(ds)["test"]
    if test:
        raise UcapError(f"{flag} {ds.path} holds {test} episodes on test layouts (a --split test dataset, or a mix "
                        "holding one); train and validate on train and val data only")


def shared_layouts(train: list[Dataset], val: Dataset) -> int:
    """How many of ``val``'s layouts some dataset of ``train`` holds too (by content hash)."""
    seen = np.unique(np.concatenate([d.start_hashes for d in train]))
    return int(np.isin(np.unique(val.start_hashes), seen).sum())


def open_dataset(path: str | Path) -> Dataset:
    """Open a complete dataset or mix; raises :class:`UcapError` on anything wrong with it."""
    path = Path(path)
    group, attrs = _open_group(path)
    if attrs.get("kind") == "mix":
        sources = []
        for entry in attrs["sources"]:
            source_path = (path / entry["path"]).resolve()
            sgroup, sattrs = _open_group(source_path)
            if sattrs.get("kind") != "episodes":
                raise UcapError(f"{source_path}: a mix can only reference plain datasets")
            if sattrs["content_hash"] != entry["content_hash"]:
                raise UcapError(f"{path}: source {source_path} changed since the mix was made "
                                "(content hash differs); re-run `ucap data mix`")
            sources.append(_Source.open(source_path, sgroup, sattrs))
        return Dataset(path, attrs, sources)
    return Dataset(path, attrs, [_Source.open(path, group, attrs)])


def write_mix(paths: list[str | Path], out: str | Path, command: str = "") -> Path:
    """A pooled dataset over ``paths`` (in that order) without copying frames."""
    out = Path(out)
    if not paths:
        raise UcapError("give at least one dataset to mix")
    datasets = [open_dataset(p) for p in paths]
    levels = {d.level for d in datasets}
    if len(levels) != 1:
        raise UcapError(f"cannot mix datasets of different levels: {', '.join(sorted(levels))}")
    check_one_observation({str(d.path): d.observation for d in datasets})
    splits = {d.attrs.get("split") for d in datasets}
    sources = [s for d in datasets for s in d.sources]
    resolved = [s.path.resolve() for s in sources]
    if len(set(resolved)) != len(resolved):
        raise UcapError("the same dataset is listed twice")
    hashes = [s.attrs["content_hash"] for s in sources]
    if len(set(hashes)) != len(hashes):
        raise UcapError("two of the datasets hold the same episodes (a copy: the same content hash); list it once")
    agents, layouts = np.concatenate([d.agents for d in datasets]), np.concatenate([d.start_hashes for d in datasets])
    pairs = np.unique(np.stack([agents.astype(np.int64), layouts]), axis=1).shape[1]
    if pairs != len(agents):
        raise UcapError(f"the datasets hold {len(agents) - pairs} episodes twice (one agent on one layout); a mix "
                        "holds each episode once: mix datasets of other layouts or agents")
    if out.resolve() in resolved or any(out.resolve() in p.parents for p in resolved):
        raise UcapError(f"--out {out} would overwrite one of the datasets being mixed")
    with output_lock(out):
        return _write_mix(datasets, sources, levels.pop(), splits, out, command)


def _write_mix(datasets: list[Dataset], sources: list[_Source], level: str, splits: set, out: Path,
               command: str) -> Path:
    """The mix, written while holding the lock of ``out``."""
    if out.exists():
        try:
            existing_kind = open_dataset(out).kind
        except UcapError:
            existing_kind = None
        if existing_kind != "mix":
            raise UcapError(f"{out} already exists and is not a mix; remove it or choose another --out")
    tmp = out.with_name(out.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    group = zarr.open_group(str(tmp), mode="w")
    agents = np.concatenate([d.agents for d in datasets])
    group.create_array("episode_agent", data=agents, chunks=(1 << 16,), compressors=_COMPRESSOR)
    counts = {}
    for a in agents.tolist():
        counts[a] = counts.get(a, 0) + 1
    _finish(group, {
        "format": FORMAT, "format_version": FORMAT_VERSION, "kind": "mix", "level": level,
        **({} if datasets[0].observation == "full" else {"observation": datasets[0].observation}),
        "split": splits.pop() if len(splits) == 1 else "mixed",
        "sources": [{"path": os.path.relpath(s.path.resolve(), out.resolve()),
                     "content_hash": s.attrs["content_hash"], "episodes": s.attrs["num_episodes"]}
                    for s in sources],
        "num_episodes": int(len(agents)), "agent_counts": {str(k): v for k, v in sorted(counts.items())},
        "command": command, "ucap_version": __version__,
        "content_hash": hashlib.sha256("".join(s.attrs["content_hash"] for s in sources).encode()).hexdigest(),
    })
    _atomic_replace_dir(tmp, out)
    return out
