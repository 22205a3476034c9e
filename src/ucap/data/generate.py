"""Expert dataset generation: parallel, resumable, deterministic, shardable.

A dataset of ``N`` episodes is cut into blocks of ``block_size`` episodes.
Block ``j`` walks its own candidate seed stream (:mod:`ucap.world.seeds`) and
keeps, in order, every layout that belongs to the split, is new within the
block, and whose expert plan has at least ``min_length`` actions. A block
depends only on the config and on ``j``, so::

    the same arguments -> the same blocks -> the same dataset,

whatever the number of workers, machines or interruptions. Blocks are
written as soon as they are done (atomically: temporary file, then rename)
into ``PATH.parts/``; a re-run reuses finished blocks and redoes the rest, so
``kill -9`` at any moment loses at most the blocks in flight. Assembly then
walks the blocks in order, drops layouts already seen in an earlier block
(so no layout repeats within a dataset), and writes ``PATH`` atomically.

``--shard i/n`` computes only the blocks ``j`` with ``j % n == i`` into a
shard directory; ``ucap data merge`` assembles the shards into the dataset a
single machine would have made.

A block file records its config's fingerprint and its own index, so a file
from another config or another block is redone, never reused. A request that
cannot fit is refused before it starts (:func:`check_resources`), and a block
that keeps finding no acceptable layout gives up (:data:`MAX_REJECTED`)
instead of searching forever. Every output is written under its lock
(:mod:`ucap.core.locks`): a second writer is refused.
"""

from __future__ import annotations

import hashlib
import json
import math
import multiprocessing as mp
import os
import pickle
import shutil
import signal
import time
from dataclasses import asdict, dataclass, field
from multiprocessing.connection import wait
from pathlib import Path
from typing import Callable

import numpy as np

from ucap.core.digests import write_json_atomic
from ucap.core.embodiments import PRIMITIVES, get_embodiment, register_definitions, user_embodiments
from ucap.core.errors import UcapError
from ucap.core.locks import output_lock
from ucap.core.options import option
from ucap.core.resources import available_memory as _available_memory
from ucap.core.resources import size as _size
from ucap.data.observed import observation_attrs
from ucap.data.store import DatasetWriter
from ucap.world.envs import get_level, make_env
from ucap.world.expert import expert_plan
from ucap.world.seeds import SPLITS, candidate_seed, check_split, layout_hash, split_of

#: Bump when anything that changes generated episodes changes (env, expert, seeds).
GENERATOR_VERSION = 1
#: Extra episodes per block, to replace layouts that repeat an earlier block.
SPARE_FRACTION = 0.02
#: A block gives up once it has rejected more layouts of its split than this plus 100 per accepted one
#: (``ucap expert`` allows 1,000 + 100 per episode): a --min-length that no layout reaches must not hang.
MAX_REJECTED = 1000


def default_block_size(level: str) -> int:
    return 250 if get_level(level).name == "goto-distractor-large" else 1000


@dataclass(frozen=True)
class GenerationConfig:
    """Everything that determines a dataset's content."""

    level: str = option(help="goto, goto-distractor or goto-distractor-large")
    agent: str = option(help="agent name, id or definition NAME=PRIMITIVE,PRIMITIVE,...[@egocentric|@pixels]")
    episodes: int = option(help="number of episodes", minimum=1)
    split: str = option("train", "the split whose layouts to use (splits are disjoint by layout content)",
                        choices=SPLITS)
    seed: int = option(0, "root seed of the layout stream", minimum=0)
    min_length: int = option(4, "skip layouts whose expert plan has fewer actions", minimum=0)
    block_size: int = option(0, "episodes per block (part of the dataset's definition; 0: the level's default)",
                             minimum=0)

    def __post_init__(self):
        object.__setattr__(self, "level", get_level(self.level).name)
        object.__setattr__(self, "agent", get_embodiment(self.agent).name)
        check_split(self.split)
        if self.episodes < 1:
            raise UcapError(f"--episodes must be >= 1, got {self.episodes}")
        if self.seed < 0 or self.min_length < 0 or self.block_size < 0:
            raise UcapError("--seed, --min-length and --block-size must be >= 0")
        if self.block_size == 0:
            object.__setattr__(self, "block_size", default_block_size(self.level))

    @property
    def num_blocks(self) -> int:
        return math.ceil(self.episodes / self.block_size)

    def quota(self, block: int) -> int:
        """Episodes block ``block`` contributes to the dataset."""
        return min(self.block_size, self.episodes - block * self.block_size)

    def generated(self, block: int) -> int:
        """Episodes generated for a block: its quota plus spares."""
        q = self.quota(block)
        return q + max(2, math.ceil(SPARE_FRACTION * q))

    @property
    def total_generated(self) -> int:
        """Episodes generated for all blocks (what a progress bar counts), without a loop over blocks."""
        full, last = divmod(self.episodes, self.block_size)
        return full * self.generated(0) + (self.generated(full) if last else 0)

    @property
    def stream(self) -> str:
        return f"{self.level}/{self.agent}"

    def block_fingerprint(self) -> str:
        """What a block's content depends on (not ``episodes``: blocks are prefix-stable)."""
        emb = get_embodiment(self.agent)
        key = {"v": GENERATOR_VERSION, "level": self.level, "agent": emb.name, "actions": emb.actions,
               "split": self.split, "seed": self.seed, "min_length": self.min_length,
               "block_size": self.block_size, **observation_attrs(emb)}
        return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class Block:
    """The episodes of one block, as flat arrays."""

    frames: np.ndarray       # (F, W, H, 3)
    directions: np.ndarray   # (F,)
    actions: np.ndarray      # (A,)
    rewards: np.ndarray      # (A,)
    lengths: np.ndarray      # (E,)
    seeds: np.ndarray        # (E,)
    hashes: np.ndarray       # (E,)
    missions: list[str] = field(default_factory=list)
    candidates: int = 0      # seeds tried

    def save(self, path: Path, fingerprint: str, index: int) -> None:
        tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
        with open(tmp, "wb") as f:
            np.savez(f, frames=self.frames, directions=self.directions, actions=self.actions,
                     rewards=self.rewards, lengths=self.lengths, seeds=self.seeds, hashes=self.hashes,
                     missions=np.array(self.missions, dtype=str), candidates=np.array(self.candidates),
                     fingerprint=np.array(fingerprint), block=np.array(index))
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: Path, fingerprint: str, index: int) -> "Block | None":
        """Finished block ``index``, or None when missing, damaged, made by another config or another
        block's file (a file renamed or copied over it)."""
        try:
            with np.load(path, allow_pickle=False) as z:
                if not _is_block(z, fingerprint, index):
                    return None
                return cls(z["frames"], z["directions"], z["actions"], z["rewards"], z["lengths"],
                           z["seeds"], z["hashes"], [str(m) for m in z["missions"]], int(z["candidates"]))
        except Exception:  # missing, truncated (BadZipFile), or damaged: recompute the block
            return None

    def episode_slices(self):
        """(frame slice, action slice) of each episode."""
        f = a = 0
        for length in self.lengths.tolist():
            yield slice(f, f + length + 1), slice(a, a + length)
            f += length + 1
            a += length


def generate_block(config: GenerationConfig, block: int, count: int | None = None,
                   progress: Callable[[int], None] | None = None) -> Block:
    """The first ``count`` accepted episodes of block ``block`` (default: quota + spares)."""
    count = config.generated(block) if count is None else count
    env = make_env(config.level, config.agent)
    frames, directions, actions, rewards = [], [], [], []
    lengths, seeds, hashes, missions, seen = [], [], [], [], set()
    index = tried = no_plan = 0
    while len(lengths) < count:
        if tried - len(lengths) > MAX_REJECTED + 100 * len(lengths):
            if 2 * no_plan > tried - len(lengths):  # mostly layouts the agent cannot solve at all
                actions = ", ".join(PRIMITIVES[a].name for a in env.embodiment.actions)
                raise UcapError(f"the expert found no plan for agent {config.agent} on {no_plan} of {tried} layouts "
                                f"of {config.level}: its actions ({actions}) cannot reach the objects; give it "
                                "moves and turns that can")
            raise UcapError(f"only {len(lengths)} of {tried} layouts of the {config.split} split (block {block}) "
                            f"were new and had a plan of at least {config.min_length} actions for {config.agent} "
                            f"on {config.level}; lower --min-length")
        seed = candidate_seed(config.seed, config.stream, block, index)
        index += 1
        obs, _ = env.reset(seed=seed)
        h = layout_hash(env.full_grid(), obs["mission"])  # the layout, whatever the agent sees
        if split_of(h) != config.split:
            continue
        tried += 1
        if h in seen:
            continue
        plan = expert_plan(env)
        no_plan += plan is None
        if plan is None or len(plan) < config.min_length:
            continue
        ep_frames, ep_dirs, ep_rewards = [obs["image"]], [obs["direction"]], []
        for a in plan:
            obs, reward, terminated, truncated, info = env.step(a)
            ep_frames.append(obs["image"])
            ep_dirs.append(obs["direction"])
            ep_rewards.append(reward)
        if not info["success"]:
            raise AssertionError(f"expert plan failed on {config.level} seed {seed} for {config.agent}")
        seen.add(h)
        frames.append(np.stack(ep_frames))
        directions.append(np.array(ep_dirs, dtype=np.uint8))
        actions.append(np.array(plan, dtype=np.uint8))
        rewards.append(np.array(ep_rewards, dtype=np.float32))
        lengths.append(len(plan))
        seeds.append(seed)
        hashes.append(h)
        missions.append(obs["mission"])
        if progress is not None:
            progress(1)
    return Block(np.concatenate(frames), np.concatenate(directions), np.concatenate(actions),
                 np.concatenate(rewards), np.array(lengths, dtype=np.int32), np.array(seeds, dtype=np.int64),
                 np.array(hashes, dtype=np.int64), missions, index)


# --- running blocks in parallel ------------------------------------------------
#
# Plain processes, not a multiprocessing.Pool: a Pool's cleanup takes the task queue's lock, which an idle
# worker holds while it waits for a task, so Ctrl-C could hang it (seen under load). Here the workers take
# jobs from a shared index, write their blocks themselves and report once, on a pipe of their own; the parent
# waits on their sentinels and touches no lock a worker may hold.


def _worker(jobs: list, next_job, done_counts, slot: int, conn, embodiments: list[dict]) -> None:
    """Generate blocks until none is left. Ctrl-C and SIGTERM are the parent's to report: a worker that gets
    either leaves at once, printing nothing (no ``Process ForkProcess-1:`` traceback)."""
    for stop in _STOP_SIGNALS:  # a signal the parent ignores (a job started in the background) stays ignored
        if signal.getsignal(stop) is not signal.SIG_IGN:
            signal.signal(stop, _exit_quietly)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, _STOP_SIGNALS)  # the parent blocked them around the start

    def progress(n: int) -> None:
        done_counts[slot] += n  # this worker's own slot: no lock

    try:
        register_definitions(embodiments)
        while True:
            with next_job.get_lock():
                index = next_job.value
                next_job.value += 1
            if index >= len(jobs):
                break
            config, block, path, fingerprint = jobs[index]
            generate_block(config, block, progress=progress).save(Path(path), fingerprint, block)
        conn.send(None)
    except Exception as error:  # the parent re-raises it
        conn.send(_picklable(error))
    conn.close()


_STOP_SIGNALS = {signal.SIGINT, signal.SIGTERM}


def _exit_quietly(signum, frame) -> None:
    os._exit(128 + signum)  # no cleanup to wait in: a half-written block is a *.tmp file the next run removes


def _picklable(error: Exception) -> Exception:
    try:
        pickle.loads(pickle.dumps(error))
        return error
    except Exception:
        return RuntimeError(f"{type(error).__name__}: {error}")


def _stop(workers: list) -> None:
    for worker in workers:
        if worker.is_alive():
            worker.terminate()
    for worker in workers:
        worker.join(5)
        if worker.is_alive():
            worker.kill()
            worker.join()


def block_path(parts: Path, block: int) -> Path:
    return parts / f"block-{block:06d}.npz"


def run_blocks(config: GenerationConfig, parts: Path, blocks: list[int], workers: int,
               progress: Callable[[int], None] | None = None) -> None:
    """Compute every block in ``blocks`` that ``parts`` does not already hold."""
    parts.mkdir(parents=True, exist_ok=True)
    for stale in parts.glob("*.tmp"):
        stale.unlink()
    fingerprint = config.block_fingerprint()
    todo = []
    for b in blocks:
        if Block.load(block_path(parts, b), fingerprint, b) is None:
            todo.append(b)
        elif progress is not None:
            progress(config.generated(b))
    if not todo:
        return
    jobs = [(config, b, str(block_path(parts, b)), fingerprint) for b in todo]
    if workers <= 1 or len(todo) == 1:
        for config_, b, path, fp in jobs:
            generate_block(config_, b, progress=progress).save(Path(path), fp, b)
        return
    _run_in_processes(jobs, min(workers, len(todo)), progress)


def _run_in_processes(jobs: list, n: int, progress: Callable[[int], None] | None) -> None:
    ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else mp.get_context()
    next_job, done_counts = ctx.Value("q", 0), ctx.Array("q", n, lock=False)
    pipes = [ctx.Pipe(duplex=False) for _ in range(n)]
    procs = [ctx.Process(target=_worker, args=(jobs, next_job, done_counts, i, send, user_embodiments()),
                         daemon=True) for i, (_, send) in enumerate(pipes)]
    try:
        # A signal that arrives between a fork and the worker's own handlers would run the parent's in it.
        signal.pthread_sigmask(signal.SIG_BLOCK, _STOP_SIGNALS)
        try:
            for proc in procs:
                proc.start()
        finally:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, _STOP_SIGNALS)
        for _, send in pipes:
            send.close()
        # Wait on the sentinels, not the pipes: a forked worker holds the others' write ends as well, so a
        # killed worker's pipe would not read as closed until every worker is gone.
        running, reported = {proc.sentinel: (proc, recv) for proc, (recv, _) in zip(procs, pipes)}, 0
        while running:
            for sentinel in wait(list(running), timeout=0.2):
                proc, recv = running.pop(sentinel)
                proc.join()
                if not recv.poll():  # it died without a word (killed)
                    if proc.exitcode in (128 + signal.SIGINT, 128 + signal.SIGTERM):
                        # Stopped by a Ctrl-C or SIGTERM that this process has not seen (yet, or at all: one
                        # sent to the workers alone): end as that signal would, through its own handler.
                        time.sleep(0.2)
                        signal.raise_signal(proc.exitcode - 128)
                    raise UcapError(f"a data-generation worker died (exit code {proc.exitcode}); the blocks it "
                                    "finished are kept: the same command goes on from them")
                error = recv.recv()
                if error is not None:
                    raise error
            if progress is not None and sum(done_counts) > reported:
                total = sum(done_counts)
                progress(total - reported)
                reported = total
        if progress is not None and sum(done_counts) > reported:
            progress(sum(done_counts) - reported)
    finally:
        _stop(procs)


# --- assembly ------------------------------------------------------------------

def _is_block(z, fingerprint: str, index: int) -> bool:
    """A block file of this config (fingerprint) and of this block (index)."""
    return str(z["fingerprint"]) == fingerprint and int(z["block"]) == index


def _block_hashes(path: Path, fingerprint: str, index: int) -> np.ndarray | None:
    """Finished block ``index``'s layout hashes (reads only those members of the file)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return z["hashes"] if _is_block(z, fingerprint, index) else None
    except Exception:  # missing, truncated (BadZipFile), damaged, or a file of before block indices
        return None


def _select(config: GenerationConfig, paths: dict[int, Path]) -> list[tuple[int, list[int]]]:
    """Which episodes of each block the dataset keeps: first occurrences, up to the block's quota."""
    fingerprint = config.block_fingerprint()
    seen: set[int] = set()
    chosen = []
    for b in range(config.num_blocks):
        hashes = _block_hashes(paths[b], fingerprint, b)
        keep, i = [], 0
        while len(keep) < config.quota(b):
            if i == len(hashes):  # rare: more repeats than spares; extend the block (prefix-stable)
                generate_block(config, b, count=2 * len(hashes)).save(paths[b], fingerprint, b)
                hashes = _block_hashes(paths[b], fingerprint, b)
            h = int(hashes[i])
            if h not in seen:
                keep.append(i)
                seen.add(h)
            i += 1
        chosen.append((b, keep))
    return chosen


def assemble(config: GenerationConfig, parts_dirs: list[Path], out: Path, attrs: dict) -> Path:
    """Write the dataset from finished blocks found in ``parts_dirs``, one block in memory at a time."""
    fingerprint = config.block_fingerprint()
    paths = {}
    for b in range(config.num_blocks):
        found = [block_path(d, b) for d in parts_dirs
                 if _block_hashes(block_path(d, b), fingerprint, b) is not None]
        if not found:
            raise UcapError(f"block {b} of {config.num_blocks} is missing from {', '.join(map(str, parts_dirs))}"
                            " (a shard is missing or unfinished)")
        paths[b] = found[0]
    chosen = _select(config, paths)
    lengths, missions = [], set()
    for b, keep in chosen:
        with np.load(paths[b], allow_pickle=False) as z:
            lengths.append(z["lengths"][keep])
            missions.update(str(m) for m in z["missions"][keep])
    env = make_env(config.level)
    grid = (env.width, env.height)
    lengths = np.concatenate(lengths).astype(np.int32)
    missions = sorted(missions)
    mission_id = {m: k for k, m in enumerate(missions)}
    num_frames = int(lengths.sum()) + config.episodes
    agent = get_embodiment(config.agent)
    seen = observation_attrs(agent, grid)  # the agent's own observations: frames of its view, no full grid
    writer = DatasetWriter(out, num_episodes=config.episodes, num_frames=num_frames, grid=grid, attrs={
        **attrs, **seen, "level": config.level, "grid": list(grid), "split": config.split,
        "num_episodes": config.episodes, "num_frames": num_frames, "missions": missions,
        "levels": [config.level], "agent_counts": {str(agent.id): config.episodes},
        "config": config.to_dict(), "generator_version": GENERATOR_VERSION,
    }, agents=[agent.id])
    try:
        for b, keep in chosen:
            block = Block.load(paths[b], fingerprint, b)
            slices = list(block.episode_slices())
            frame_idx = np.concatenate([np.arange(slices[i][0].start, slices[i][0].stop) for i in keep])
            action_idx = np.concatenate([np.arange(slices[i][1].start, slices[i][1].stop) for i in keep])
            writer.append("frames", block.frames[frame_idx])
            writer.append("directions", block.directions[frame_idx])
            writer.append("actions", block.actions[action_idx])
            writer.append("rewards", block.rewards[action_idx])
            writer.append("episode_length", block.lengths[keep])
            writer.append("episode_seed", block.seeds[keep])
            writer.append("episode_start_hash", block.hashes[keep])
            writer.append("episode_mission", np.array([mission_id[block.missions[i]] for i in keep]))
        starts = np.concatenate([[0], np.cumsum(lengths + 1)[:-1]]).astype(np.int64)
        writer.append("episode_frame_start", starts)
        writer.append("episode_agent", np.full(config.episodes, agent.id))
        writer.append("episode_level", np.zeros(config.episodes))
        return writer.close()
    except BaseException:
        writer.abort()
        raise


# --- the commands ----------------------------------------------------------------

def parse_shard(text: str | None) -> tuple[int, int]:
    if text is None:
        return 0, 1
    try:
        i, n = (int(v) for v in text.split("/"))
    except ValueError:
        raise UcapError(f"--shard expects i/n (e.g. 0/4), got {text!r}") from None
    if not (n >= 1 and 0 <= i < n):
        raise UcapError(f"--shard {text}: need n >= 1 and 0 <= i < n")
    return i, n


def _existing_config(out: Path) -> dict | None:
    from ucap.data.store import open_dataset
    try:
        return open_dataset(out).attrs.get("config")
    except UcapError:
        return None


def check_resources(config: GenerationConfig, out: Path, workers: int, blocks: int | None = None) -> None:
    """Refuse a generation that cannot fit before it starts, instead of filling the memory or the disk.

    What is compared is a lower bound of the need (every episode as short as ``min_length`` allows): the
    block files (uncompressed, all kept until assembly) against the free disk where ``out`` goes, and the
    blocks being generated at once plus the assembly's tables (some 64 bytes per episode) against the
    available memory. ``blocks``: how many blocks this call makes (a shard's share; default all).
    """
    env = make_env(config.level, config.agent)
    frame_bytes = int(np.prod(env.observation_space["image"].shape))
    episode_bytes = (max(config.min_length, 1) + 1) * frame_bytes
    blocks = config.num_blocks if blocks is None else blocks
    disk = min(blocks * config.block_size, config.episodes) * episode_bytes
    memory = min(workers, blocks) * config.generated(0) * episode_bytes + config.episodes * 64
    where = Path(os.path.abspath(out)).parent
    while not where.exists():
        where = where.parent
    free = shutil.disk_usage(where).free
    if disk > free:
        raise UcapError(f"{config.episodes} episodes need at least {_size(disk)} of disk for their blocks, "
                        f"{where} has {_size(free)} free; lower --episodes")
    available = _available_memory()
    if available is not None and memory > available:
        raise UcapError(f"{config.episodes} episodes in blocks of {config.block_size} need at least "
                        f"{_size(memory)} of memory, {_size(available)} is available; lower --episodes, "
                        "--block-size or --workers")


def _remove_if_empty(parts: Path) -> None:
    """A failed generation leaves no parts directory that holds no finished block."""
    if parts.is_dir() and all(p.name.endswith(".tmp") for p in parts.iterdir()):
        shutil.rmtree(parts)


def generate(config: GenerationConfig, out: str | Path, workers: int | None = None,
             shard: str | None = None, command: str = "",
             progress: Callable[[int], None] | None = None) -> Path:
    """Generate (or finish generating) a dataset, or one shard of it, holding the lock of ``out``."""
    out = Path(out)
    workers = workers or os.cpu_count() or 1
    i, n = parse_shard(shard)
    with output_lock(out):
        if n > 1:  # a shard: its blocks plus a manifest, written last
            check_resources(config, out, workers, blocks=len(range(i, config.num_blocks, n)))
            blocks = list(range(i, config.num_blocks, n))
            try:
                run_blocks(config, out, blocks, workers, progress)
            except BaseException:
                _remove_if_empty(out)
                raise
            manifest = {"kind": "ucap-shard", "shard": [i, n], "config": config.to_dict(), "blocks": blocks,
                        "fingerprint": config.block_fingerprint(), "command": command}
            write_json_atomic(out / "shard.json", manifest, indent=2)
            return out
        parts = out.with_name(out.name + ".parts")
        if out.exists():
            existing = _existing_config(out)
            if existing == config.to_dict():
                shutil.rmtree(parts, ignore_errors=True)  # left over if killed right after assembly
                if progress is not None:
                    progress(config.total_generated)
                return out  # already complete
            what = "was made with different settings" if existing is not None else "is not a complete dataset"
            raise UcapError(f"{out} already exists and {what}; remove it or choose another --out")
        check_resources(config, out, workers)
        try:
            run_blocks(config, parts, list(range(config.num_blocks)), workers, progress)
        except BaseException:
            _remove_if_empty(parts)
            raise
        path = assemble(config, [parts], out, {"command": command})
        shutil.rmtree(parts)
        return path


def _read_shard(d: Path) -> dict:
    """A shard's manifest, its digest and fields checked: one line for anything wrong with it."""
    from ucap.core.digests import note_unverified, read_sealed_json

    if not (d / "shard.json").is_file():
        raise UcapError(f"{d} is not a finished shard (no shard.json); re-run its generation")
    manifest = read_sealed_json(d / "shard.json", "shard manifest", note=False)
    shard = manifest.get("shard")
    if not (manifest.get("kind") == "ucap-shard" and isinstance(manifest.get("config"), dict) and isinstance(
            shard, list) and len(shard) == 2 and all(type(v) is int for v in shard) and 0 <= shard[0] < shard[1]):
        raise UcapError(f"{d}/shard.json is damaged: not what `ucap data generate --shard` writes; re-run it")
    if "sha256" not in manifest:
        note_unverified(d / "shard.json")
    return manifest


def merge(shard_dirs: list[str | Path], out: str | Path, command: str = "") -> Path:
    """Join the shards of one generation into the dataset a single run would make."""
    manifests = [_read_shard(Path(d)) for d in shard_dirs]
    configs = {json.dumps(m["config"], sort_keys=True) for m in manifests}
    if len(configs) != 1:
        raise UcapError("the shards were generated with different settings")
    try:
        config = GenerationConfig(**manifests[0]["config"])
    except (TypeError, UcapError) as error:
        raise UcapError(f"{shard_dirs[0]}/shard.json is damaged: its config is not a generation's ({error})") from None
    n = {m["shard"][1] for m in manifests}
    present = {m["shard"][0] for m in manifests}
    if len(n) != 1 or present != set(range(n.pop())):
        raise UcapError(f"shards {sorted(present)} do not form a complete set of {manifests[0]['shard'][1]}")
    out = Path(out)
    with output_lock(out):
        if out.exists():
            raise UcapError(f"{out} already exists; remove it or choose another --out")
        command = command or manifests[0].get("command", "")
        return assemble(config, [Path(d) for d in shard_dirs], out, {"command": command})
