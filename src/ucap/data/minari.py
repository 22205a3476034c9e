"""Export ucap datasets to Minari, Farama's offline-RL dataset format, and import them back.

Minari is how this ecosystem shares offline data, so an export lets anyone
load ucap's expert episodes with ``minari.load_dataset`` and no ucap code.
The mapping, per episode of ``T`` actions::

    observations["image"]      (T+1, W, H, 3) uint8   ucap frames       Box(0, 255, (W, H, 3), uint8)
    observations["direction"]  (T+1,)         int64   ucap directions   Discrete(4)
    observations["mission"]    T+1 strings            the instruction   Text(MISSION_MAX_LENGTH, MISSION_CHARSET)
    actions                    (T,)           int64   primitive ids     Discrete(19)
    rewards                    (T,)           float32 ucap rewards
    terminations               (T,)           bool    reward > 0 (BabyAI's reward is positive exactly on success)
    truncations                (T,)           bool    all False (ucap episodes never reach the step limit)
    episode metadata           seed (the layout seed), agent (embodiment id), agent_name, start_hash
    dataset metadata["ucap"]   format version, kind, level, grid, split, missions, the embodiment table,
                               the source's content hash and its attributes (config, command, ...)

The environment spec is recorded: the level's gym id with its ``ucap.world.envs``
entry point (and the agent, when the dataset has one), so loading needs
nothing but Minari and ``dataset.recover_environment()`` needs ucap installed,
not imported or online (pass ``agent=`` for a mix of agents).

Only datasets that carry ``metadata["ucap"]`` import: a foreign Minari
dataset with the same spaces lacks the level, the embodiment of each episode
and the layout seeds that ucap's splits and models rely on, and guessing them
would silently give wrong data.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import inspect
import json
import os
import re
import shutil
import string
import warnings
from pathlib import Path

import gymnasium
import numpy as np
from gymnasium import spaces

from ucap.core import __version__
from ucap.core.embodiments import NUM_PRIMITIVES, embodiment_table, get_embodiment, register_embodiment
from ucap.core.errors import UcapError
from ucap.core.locks import check_output, output_lock
from ucap.data.observed import require_full
from ucap.data.store import FORMAT, FORMAT_VERSION, Dataset, DatasetWriter, open_dataset
from ucap.world.envs import get_level
from ucap.world.seeds import layout_hash

#: The formats ``ucap data export/import --format`` knows.
FORMATS = ("minari",)
#: Every BabyAI/minigrid mission is lower-case words, spaces and commas; this leaves room to spare.
MISSION_CHARSET = string.ascii_letters + string.digits + " ,.'-"
MISSION_MAX_LENGTH = 512
#: Episodes are read and written in batches of about this many frames (one storage chunk read per batch).
BATCH_FRAMES = 1 << 16
#: Attributes that :class:`DatasetWriter` sets itself; the rest of a dataset's attributes travel in the export.
_WRITER_ATTRS = {"format", "format_version", "kind", "ucap_version", "embodiments", "checksums", "content_hash",
                 "attrs_sha256", "complete"}
_EPISODE_KEYS = ("seed", "agent", "agent_name", "start_hash")


def _minari():
    try:
        import minari
    except ImportError:
        raise UcapError("Minari export and import need the minari package: pip install 'ucap[minari]'") from None
    return minari


@contextlib.contextmanager
def _minari_errors(what: str):
    """Minari's missing storage back end (h5py) and bad-file errors as one clear UcapError."""
    try:
        yield
    except ImportError as error:
        raise UcapError(f"{what}: {error}") from None
    except (ValueError, KeyError, OSError, AssertionError) as error:
        raise UcapError(f"{what}: {type(error).__name__}: {error}") from None


def observation_space(grid: tuple[int, int]) -> spaces.Dict:
    """The Minari observation space of a ``grid = (W, H)`` level (minigrid's, with Text for the mission)."""
    width, height = grid
    return spaces.Dict({
        "image": spaces.Box(0, 255, (width, height, 3), np.uint8),
        "direction": spaces.Discrete(4),
        "mission": spaces.Text(MISSION_MAX_LENGTH, min_length=1, charset=MISSION_CHARSET),
    })


def action_space() -> spaces.Discrete:
    return spaces.Discrete(NUM_PRIMITIVES)


def default_dataset_id(dataset: Dataset) -> str:
    """``ucap/<level>/<name>-v0``, the name from the dataset's file name."""
    name = re.sub(r"[^-\w]+", "-", dataset.path.name.removesuffix(".zarr")).strip("-") or "dataset"
    return f"ucap/{dataset.level}/{name}-v0"


def _check_dataset_id(dataset_id: str) -> None:
    from minari.dataset.minari_dataset import parse_dataset_id

    try:
        parse_dataset_id(dataset_id)
    except (ValueError, TypeError):  # TypeError: minari 0.5 fails that way on an id without -vN
        raise UcapError(f"bad Minari dataset id {dataset_id!r}: use (namespace/)name-vN, "
                        "e.g. ucap/goto-distractor/std-train-v0") from None


@contextlib.contextmanager
def _datasets_root(root: Path):
    """Point Minari at ``root``: 0.5 reads its local root from MINARI_DATASETS_PATH only, so this sets it
    for the duration (not thread-safe)."""
    previous = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root.resolve())
    try:
        yield
    finally:
        if previous is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = previous


# --- export ----------------------------------------------------------------------------------

def _episode_batches(dataset: Dataset):
    """The dataset's episodes in order, as lists; each list's arrays come from one contiguous read."""
    first = 0
    for source in dataset.sources:
        g, t = source.group, source.tables
        starts = t["episode_frame_start"].astype(np.int64)
        lengths = t["episode_length"].astype(np.int64)
        ends = starts + lengths + 1
        j = 0
        while j < len(starts):
            stop = max(j + 1, int(np.searchsorted(ends, starts[j] + BATCH_FRAMES, side="right")))
            f0, f1 = int(starts[j]), int(ends[stop - 1])
            a0, a1 = f0 - j, f1 - stop  # action t of episode k is at frame_start - k + t
            frames, directions = g["frames"][f0:f1], g["directions"][f0:f1]
            actions, rewards = g["actions"][a0:a1], g["rewards"][a0:a1]
            batch = []
            for k in range(j, stop):
                i = first + k
                fs = slice(starts[k] - f0, ends[k] - f0)
                as_ = slice(starts[k] - k - a0, starts[k] - k - a0 + lengths[k])
                batch.append({"frames": frames[fs], "directions": directions[fs], "actions": actions[as_],
                              "rewards": rewards[as_], "mission": dataset.missions[dataset.mission_ids[i]],
                              "agent": int(dataset.agents[i]), "seed": int(dataset.seeds[i]),
                              "start_hash": int(dataset.start_hashes[i])})
            yield batch
            j = stop
        first += len(starts)


def _episode_buffer(episode: dict):
    from minari.data_collector import EpisodeBuffer

    rewards = episode["rewards"].astype(np.float32)
    return EpisodeBuffer(
        seed=episode["seed"],
        observations={"image": episode["frames"], "direction": episode["directions"].astype(np.int64),
                      "mission": [episode["mission"]] * len(episode["frames"])},
        actions=episode["actions"].astype(np.int64), rewards=rewards,
        terminations=rewards > 0, truncations=np.zeros(len(rewards), dtype=bool),
        infos={})  # stored as an empty group: Minari's EpisodeData expects a dict


def _digest_episode(h, frames, directions, actions, rewards, agent: int, seed: int, start_hash: int,
                    mission: str) -> None:
    """Add one episode to ``h`` (a SHA-256): the export records the digest of every episode, the import
    compares the episodes it reads with it."""
    for values, dtype in ((frames, np.uint8), (directions, np.uint8), (actions, np.uint8), (rewards, np.float32)):
        values = np.asarray(values)
        h.update(f"{values.shape}".encode())
        h.update(np.ascontiguousarray(values, dtype=dtype).tobytes())
    h.update(json.dumps([int(agent), int(seed), int(start_hash), mission]).encode())


def _restored_attrs(dataset: Dataset) -> dict:
    """What the import writes back as the dataset's attributes (a mix becomes a plain dataset)."""
    counts = {str(int(a)): int(n) for a, n in zip(*np.unique(dataset.agents, return_counts=True))}
    attrs = {"level": dataset.level, "grid": list(dataset.grid), "split": dataset.attrs.get("split"),
             "num_episodes": dataset.num_episodes, "num_frames": dataset.num_frames,
             "missions": list(dataset.missions), "levels": [dataset.level], "agent_counts": counts,
             "command": dataset.attrs.get("command", "")}
    if dataset.kind == "mix":
        attrs["mixed_from"] = [{"config": s.attrs.get("config"), "content_hash": s.attrs["content_hash"],
                                "episodes": s.attrs["num_episodes"]} for s in dataset.sources]
    else:
        attrs.update({k: v for k, v in dataset.attrs.items() if k not in _WRITER_ATTRS})
    return attrs


def _ucap_metadata(dataset: Dataset, episodes_sha256: str) -> dict:
    return {"episodes_sha256": episodes_sha256, "format": FORMAT, "format_version": FORMAT_VERSION, "ucap_version": __version__,
            "kind": dataset.kind, "level": dataset.level, "gym_id": get_level(dataset.level).gym_id,
            "grid": list(dataset.grid), "split": dataset.attrs.get("split"), "missions": list(dataset.missions),
            "content_hash": dataset.content_hash, "embodiments": json.loads(embodiment_table()),
            "attrs": _restored_attrs(dataset)}


def _env_spec(dataset: Dataset):
    """The level's gym spec, with the agent when there is one (gym.make imports its entry point itself)."""
    spec = gymnasium.spec(get_level(dataset.level).gym_id)
    agents = np.unique(dataset.agents)
    if len(agents) == 1:
        spec = dataclasses.replace(spec, kwargs={**spec.kwargs, "agent": get_embodiment(int(agents[0])).name})
    return spec


def _description(dataset: Dataset) -> str:
    names = ", ".join(get_embodiment(int(a)).name for a in np.unique(dataset.agents))
    return (f"ucap {dataset.kind} dataset {dataset.path.name}: {dataset.num_episodes} episodes on "
            f"{dataset.level} ({dataset.attrs.get('split')} split), agents {names}. "
            "Episode metadata: seed (layout seed), agent (ucap embodiment id), agent_name, start_hash; "
            "metadata['ucap'] restores the ucap dataset (ucap data import --format minari).")


def export_minari(dataset_path: str | Path, out_dir: str | Path, dataset_id: str | None = None) -> Path:
    """Write the ucap dataset (or mix) at ``dataset_path`` as Minari dataset ``dataset_id`` under the
    Minari root ``out_dir``; returns the dataset's directory ``out_dir/<dataset_id>``.

    Load it with ``MINARI_DATASETS_PATH=out_dir`` and ``minari.load_dataset(dataset_id)``.
    """
    minari = _minari()
    dataset = open_dataset(dataset_path)
    require_full(dataset.observation, "the Minari export (a full-grid observation space)")
    dataset_id = dataset_id or default_dataset_id(dataset)
    _check_dataset_id(dataset_id)
    root = Path(out_dir)
    target = check_output(root / dataset_id, directory=True)  # never inside a dataset, a loop of links...
    if target.exists():
        raise UcapError(f"{target} already exists; remove it or choose another --id")
    obs_space = observation_space(dataset.grid)
    for mission in dataset.missions:
        if not obs_space["mission"].contains(mission):
            raise UcapError(f"mission {mission!r} does not fit Minari's Text space (at most "
                            f"{MISSION_MAX_LENGTH} characters of {MISSION_CHARSET!r})")
    options = {"env": _env_spec(dataset), "observation_space": obs_space, "action_space": action_space(),
               "algorithm_name": ("ucap example trajectories" if dataset.attrs.get("split") == "examples"
                                  else "ucap shortest-path expert"),
               "author": "ucap", "description": _description(dataset), "requirements": ["ucap"],
               "data_format": "hdf5"}
    if "jpeg_encoding" in inspect.signature(minari.create_dataset_from_buffers).parameters:
        options["jpeg_encoding"] = False  # 0.5.4 JPEG-encodes large uint8 images by default: lossy
    root.mkdir(parents=True, exist_ok=True)
    with output_lock(target), _datasets_root(root), warnings.catch_warnings(), \
            _minari_errors(f"cannot export to {target}"):
        warnings.filterwarnings("ignore", category=UserWarning, module=r"minari\.")  # author_email etc. unset
        try:
            exported, digest = None, hashlib.sha256()
            for batch in _episode_batches(dataset):
                for e in batch:
                    _digest_episode(digest, e["frames"], e["directions"], e["actions"], e["rewards"], e["agent"],
                                    e["seed"], e["start_hash"], e["mission"])
                buffers = [_episode_buffer(e) for e in batch]
                if exported is None:
                    exported = minari.create_dataset_from_buffers(dataset_id, buffers, **options)
                    first = 0
                else:
                    first = exported.storage.total_episodes
                    exported.update_dataset_from_buffer(buffers)
                exported.storage.update_episode_metadata(
                    [{"agent": e["agent"], "agent_name": get_embodiment(e["agent"]).name,
                      "start_hash": e["start_hash"]} for e in batch], range(first, first + len(batch)))
            # Last, so an interrupted export is never taken for a complete one.
            exported.storage.update_metadata({"ucap": _ucap_metadata(dataset, digest.hexdigest())})
        except BaseException:
            shutil.rmtree(target, ignore_errors=True)
            raise
    return target


# --- import ----------------------------------------------------------------------------------

def _local_root() -> Path:
    """Minari's local datasets root, read the way minari does but without creating it."""
    return Path(os.environ.get("MINARI_DATASETS_PATH") or Path.home() / ".minari" / "datasets")


def _open_minari(source: str | Path):
    """A Minari dataset from its directory (or its ``data`` directory), else from its id in the local root."""
    minari = _minari()
    path = Path(source)
    if not path.is_dir():
        path = _local_root() / str(source)
        if not path.is_dir():
            raise UcapError(f"no Minari dataset {source}: not a directory, nor a dataset id under "
                            f"{_local_root()} (MINARI_DATASETS_PATH)")
    data = path / "data" if (path / "data" / "metadata.json").exists() else path
    if not (data / "metadata.json").exists():
        raise UcapError(f"{path} is not a Minari dataset (no data/metadata.json)")
    with _minari_errors(f"{source} is not a readable Minari dataset"):
        return minari.MinariDataset(data)


def _check_spaces(md, source) -> tuple[int, int]:
    """The grid of a dataset whose spaces are ucap's; a UcapError naming the first difference otherwise."""
    obs, act = md.observation_space, md.action_space
    image = obs.spaces.get("image") if isinstance(obs, spaces.Dict) else None
    if not (isinstance(image, spaces.Box) and image.dtype == np.uint8 and len(image.shape) == 3
            and image.shape[2] == 3):
        raise UcapError(f"{source}: the observation space must be a Dict with a uint8 'image' of shape (W, H, 3), "
                        f"got {obs}")
    if obs.spaces.get("direction") != spaces.Discrete(4) or not isinstance(obs.spaces.get("mission"), spaces.Text):
        raise UcapError(f"{source}: the observation space needs 'direction' Discrete(4) and 'mission' Text, "
                        f"got {obs}")
    if act != action_space():
        raise UcapError(f"{source}: the action space must be ucap's Discrete({NUM_PRIMITIVES}), got {act}")
    return image.shape[0], image.shape[1]


def _check_agents(meta: dict, agent_ids: set[int], source) -> None:
    """Every agent id means the same embodiment here as where the dataset was made."""
    table = {e["id"]: e for e in meta["embodiments"]}
    for agent_id in sorted(agent_ids):
        exported = table.get(agent_id)
        if exported is None:
            raise UcapError(f"{source}: agent id {agent_id} is not in the dataset's embodiment table")
        try:
            here = get_embodiment(agent_id)
        except UcapError:  # an agent defined where the dataset was made: defined here too, as opening a dataset does
            here = register_embodiment(exported["name"], exported["actions"], id=agent_id)
        if here.name != exported["name"] or list(here.actions) != exported["actions"]:
            raise UcapError(f"{source}: agent id {agent_id} is {exported['name']!r} {exported['actions']} in the "
                            f"dataset but {here.name!r} {list(here.actions)} here")


def _ucap_meta(md, source) -> dict:
    meta = md.storage.metadata.get("ucap")
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise UcapError(f"{source} was not made by `ucap data export` (no ucap metadata): ucap needs the level, "
                        "the agent of each episode and the layout seeds, which a plain Minari dataset lacks")
    if meta.get("format_version") != FORMAT_VERSION:
        raise UcapError(f"{source} holds ucap format version {meta.get('format_version')}, this ucap reads "
                        f"version {FORMAT_VERSION}")
    return meta


def import_minari(source: str | Path, out_path: str | Path) -> Path:
    """Read a Minari dataset made by :func:`export_minari` (a directory, or an id under
    MINARI_DATASETS_PATH) back into a ucap dataset at ``out_path``.

    Frames, directions, actions, rewards, missions, agents, seeds and the
    dataset's attributes come back as they were; a mix comes back as a plain
    dataset holding its episodes.
    """
    out = check_output(out_path)
    md = _open_minari(source)
    grid = _check_spaces(md, source)
    meta = _ucap_meta(md, source)
    attrs = dict(meta["attrs"])
    if tuple(attrs["grid"]) != grid:
        raise UcapError(f"{source}: images are {grid[0]}x{grid[1]} but the ucap metadata says {attrs['grid']}")
    with _minari_errors(f"{source} is not a readable Minari dataset"):
        episode_meta = list(md.storage.get_episode_metadata(md.episode_indices))
    for i, em in enumerate(episode_meta):
        missing = [k for k in _EPISODE_KEYS if em.get(k) is None]
        if missing:
            raise UcapError(f"{source}: episode {i} lacks {', '.join(missing)} in its metadata")
    _check_agents(meta, {int(em["agent"]) for em in episode_meta}, source)
    missions = list(attrs["missions"])
    mission_id = {m: k for k, m in enumerate(missions)}
    num_episodes = len(episode_meta)
    num_frames = int(sum(int(em["total_steps"]) for em in episode_meta)) + num_episodes
    attrs["imported_from"] = {"format": "minari", "dataset_id": md.id, "path": str(md.storage.data_path),
                              "kind": meta["kind"], "content_hash": meta["content_hash"],
                              "minari_version": md.minari_version}
    with output_lock(out):  # one writer per output, as every other dataset writer
        if out.exists():
            raise UcapError(f"{out} already exists; remove it or choose another --out")
        writer = DatasetWriter(out, num_episodes=num_episodes, num_frames=num_frames, grid=grid, attrs=attrs,
                               agents=[int(em["agent"]) for em in episode_meta])
        try:
            with _minari_errors(f"{source} is not a readable Minari dataset"):
                digest = _copy_episodes(md, episode_meta, mission_id, writer, source)
            _check_content(meta, digest, writer, source)
            return writer.close()
        except BaseException:
            writer.abort()
            raise


def _check_content(meta: dict, digest: str, writer: DatasetWriter, source) -> None:
    """The episodes read must be those exported: their digest (``episodes_sha256``), or, from an export of
    before it, the content hash of the plain dataset exported (a mix's cannot be compared: one note)."""
    from ucap.core.digests import note_unverified

    if "episodes_sha256" in meta:
        if meta["episodes_sha256"] != digest:
            raise UcapError(f"{source}: its episodes do not match the digest recorded at export (episodes_sha256); "
                            "was the dataset changed after export?")
        return
    if meta.get("kind") != "episodes":
        note_unverified(source, "episodes")
        return
    checksums = {name: h.hexdigest() for name, h in writer.hashers.items()}
    content = hashlib.sha256(json.dumps([checksums, writer.attrs.get("missions"), writer.attrs.get("levels")],
                                        sort_keys=True).encode()).hexdigest()
    if content != meta.get("content_hash"):
        raise UcapError(f"{source}: its episodes do not match the content hash recorded at export; was the "
                        "dataset changed after export?")


def _copy_episodes(md, episode_meta: list[dict], mission_id: dict, writer: DatasetWriter, source) -> str:
    """Append every episode to ``writer``: step arrays in batches of about BATCH_FRAMES frames, the episode
    table at the end (it is small); the digest of the episodes read (:func:`_digest_episode`)."""
    names = ("frames", "directions", "actions", "rewards")
    digest = hashlib.sha256()
    batch: dict[str, list] = {n: [] for n in names}
    lengths, mission_ids, buffered = [], [], 0
    for i, (episode, em) in enumerate(zip(md.iterate_episodes(), episode_meta)):
        obs = episode.observations
        frames, missions = obs["image"], list(obs["mission"])
        if len(frames) != len(episode.actions) + 1 or len(set(missions)) != 1 or missions[0] not in mission_id:
            raise UcapError(f"{source}: episode {i} is not a ucap episode (frame count or mission)")
        if layout_hash(frames[0], missions[0]) != int(em["start_hash"]):
            raise UcapError(f"{source}: episode {i}'s first frame and mission do not match its start_hash "
                            "(was the dataset changed after export?)")
        if len(episode.actions) and not 0 <= int(np.min(episode.actions)) <= int(np.max(episode.actions)) < NUM_PRIMITIVES:
            raise UcapError(f"{source}: episode {i} holds an action outside 0..{NUM_PRIMITIVES - 1}")
        _digest_episode(digest, frames, obs["direction"], episode.actions, episode.rewards, em["agent"], em["seed"],
                        em["start_hash"], missions[0])
        for name, values in zip(names, (frames, obs["direction"], episode.actions, episode.rewards)):
            batch[name].append(values)
        lengths.append(len(episode.actions))
        mission_ids.append(mission_id[missions[0]])
        buffered += len(frames)
        if buffered >= BATCH_FRAMES or i == len(episode_meta) - 1:
            for name in names:
                writer.append(name, np.concatenate(batch[name]))
                batch[name].clear()
            buffered = 0
    lengths = np.array(lengths, dtype=np.int64)
    writer.append("episode_frame_start", np.concatenate([[0], np.cumsum(lengths + 1)[:-1]]))
    writer.append("episode_length", lengths)
    writer.append("episode_mission", mission_ids)
    writer.append("episode_agent", [int(em["agent"]) for em in episode_meta])
    writer.append("episode_level", np.zeros(len(episode_meta)))
    writer.append("episode_seed", [int(em["seed"]) for em in episode_meta])
    writer.append("episode_start_hash", [int(em["start_hash"]) for em in episode_meta])
    return digest.hexdigest()
