"""What an action does: the one dynamics interface inference uses, learned or hand-coded.

Snapping plans (:mod:`ucap.act.snap`: ``project``, ``feasible``, ``reach``) and the
plan diagnostics ask a :class:`Dynamics` three questions:

* ``enterable(frame)``: which cells the agent can stand on;
* ``pose_steps(frame, embodiment)``: from a pose, which of the agent's actions
  lead to which other pose, over the frame's layout (the search of ``reach``);
* ``successor(frame, action)``: the next frame, or None where the model does
  not know.

Two implementations, named by what they know:

* :class:`LearnedDynamics` (``--dynamics learned``, the default; knowledge
  ``learned``): a factored forward model learned by counting the training
  agents' transitions (the data the IVDs train on). For each primitive and
  heading it learns the pose change it makes, for each kind of cell
  whether the agent entered it or was stopped by it, and, when the agent
  stays, what the action does to each kind of cell around it (a toggle
  opens the closed door it faces: the maze's doors). Its prior is locality
  alone: an action's outcome depends on the agent's heading and on the kinds
  of cell around it. A primitive is known by its id, so an agent made of
  primitives that training agents use needs no data of its own; a new
  primitive is learned from a few of its agent's episodes
  (:meth:`LearnedDynamics.fit` on them too). What it never saw (a primitive
  or heading without data, a cell kind nobody walked into or bumped against)
  is unknown, and the search never goes there.
* :class:`TrueDynamics` (``--dynamics true``; knowledge ``learned + true
  dynamics`` in the tables): the hand-coded primitive table of
  :mod:`ucap.core.embodiments` on frames (:func:`ucap.world.step_frame`), which a
  user without a simulator does not have.

The expert, data generation and the environments keep the hand-coded table:
they are the simulator.
"""

from __future__ import annotations

import json
from collections import Counter, defaultdict
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Protocol

import numpy as np

from ucap.core.embodiments import NUM_PRIMITIVES, Embodiment, get_embodiment
from ucap.core.errors import UcapError
from ucap.core.grid import AGENT, DOOR, DOOR_OPEN, ENTERABLE
from ucap.core.options import option, validate
from ucap.data.observed import require_full
from ucap.world.frames import pose_of, pose_steps, step_frame, under_agent

Pose = tuple[int, int, int]
_NEIGHBOURS = [(ox, oy) for ox in (-1, 0, 1) for oy in (-1, 0, 1) if (ox, oy) != (0, 0)]
PoseSteps = Callable[[Pose], list[tuple[int, Pose]]]
#: ``--dynamics``: which model answers "what does this action do" at inference.
DYNAMICS = ("learned", "true")
#: What a table row that uses each dynamics knows (Table 1's ``knowledge`` column).
KNOWLEDGE = {"learned": "learned", "true": "learned + true dynamics"}
FORMAT = "ucap-dynamics"
FILE = "dynamics.json"


class Dynamics(Protocol):
    name: str

    def enterable(self, frame: np.ndarray) -> np.ndarray: ...

    def pose_steps(self, frame: np.ndarray, embodiment: Embodiment) -> PoseSteps: ...

    def successor(self, frame: np.ndarray, action: int) -> np.ndarray | None: ...


def _with_pose(frame: np.ndarray, pose: Pose) -> np.ndarray:
    """``frame`` with its agent moved to ``pose`` (the cell it leaves shows what frames hide under it)."""
    x, y, _ = pose_of(frame)
    out = frame.copy()
    if (pose[0], pose[1]) != (x, y):
        out[x, y] = under_agent(frame, x, y)
    out[pose[0], pose[1]] = (AGENT, 0, pose[2])
    return out


class TrueDynamics:
    """The hand-coded primitive table (moves check their destination, wsad turns when blocked, toggle opens
    doors): what ``reach`` and ``feasible`` used before a learned model existed."""

    name = "true"

    def enterable(self, frame: np.ndarray) -> np.ndarray:
        return np.isin(frame[..., 0], ENTERABLE) | ((frame[..., 0] == DOOR) & (frame[..., 2] == DOOR_OPEN))

    def pose_steps(self, frame: np.ndarray, embodiment: Embodiment) -> PoseSteps:
        return pose_steps(frame, embodiment)

    def successor(self, frame: np.ndarray, action: int) -> np.ndarray | None:
        return step_frame(frame, action)


TRUE_DYNAMICS = TrueDynamics()


def _kind(frame: np.ndarray, x: int, y: int) -> tuple[int, int]:
    """A cell's kind as the model sees it: object and state codes (colour does not block)."""
    width, height = frame.shape[:2]
    if not (0 <= x < width and 0 <= y < height):
        return (-1, 0)  # beyond the grid: a kind of its own
    return int(frame[x, y, 0]), int(frame[x, y, 2])


def transitions(frames: np.ndarray, actions: np.ndarray):
    """``(action, heading, (dx, dy, new heading), kind of the cell moved into or None)`` of each step of one
    episode (frames ``(L+1, X, Y, 3)``, actions ``(L,)``)."""
    for before, after, action in zip(frames[:-1], frames[1:], actions):
        x, y, d = pose_of(before)
        nx, ny, nd = pose_of(after)
        moved = (nx, ny) != (x, y)
        yield int(action), d, (nx - x, ny - y, nd), (_kind(before, nx, ny) if moved else None)


def episodes(ds, agents=None, block: int = 4096):
    """``(agent id, frames, actions)`` of each episode of dataset ``ds`` (of ``agents`` only when given),
    read a block of episodes at a time (reading them one by one costs 20x more)."""
    keep = None if agents is None else {get_embodiment(a).id for a in agents}
    for source in ds.sources:
        t = source.tables
        starts, lengths, ids = t["episode_frame_start"], t["episode_length"], t["episode_agent"]
        for first in range(0, len(starts), block):
            last = min(first + block, len(starts)) - 1
            f0, f1 = int(starts[first]), int(starts[last] + lengths[last] + 1)
            frames, actions = source.read("frames", f0, f1), source.read("actions", f0 - first, f1 - last - 1)
            for j in range(first, last + 1):
                if keep is None or int(ids[j]) in keep:
                    s, n = int(starts[j]) - f0, int(lengths[j])
                    yield int(ids[j]), frames[s:s + n + 1], actions[s - (j - first):s - (j - first) + n]


class LearnedDynamics:
    """The factored forward model of the module docstring, learned by counting.

    ``motion[(a, d)]``: how often primitive ``a`` at heading ``d`` moved the agent by ``(dx, dy)`` to heading
    ``d'``; ``stay[(a, d)]``: the headings it ended at when the agent stayed in its cell. ``entered``: how often
    the agent moved into each kind of cell; ``stopped``: how often it stayed where its action's move headed
    for one (from the cells around each stay). ``changes[(a, d, dx, dy, kind)]``: the kinds that a cell of
    ``kind`` at offset ``(dx, dy)`` became when ``a`` at heading ``d`` left the agent in its cell (mostly
    itself; a closed door in front of a toggle, open).
    """

    name = "learned"

    def __init__(self, motion=None, stay=None, entered=None, stay_kinds=None, meta: dict | None = None,
                 changes=None):
        self.motion = defaultdict(Counter, motion or {})
        self.stay = defaultdict(Counter, stay or {})
        self.entered = Counter(entered or {})
        self.stay_kinds = defaultdict(Counter, stay_kinds or {})  # (a, d) -> (dx, dy, kind there) of stays
        self.changes = defaultdict(Counter, changes or {})  # (a, d, dx, dy, kind) -> kinds it became
        self.meta = meta or {}
        self._memo: dict = {}  # what the counts predict, asked thousands of times per episode; observe() clears it

    # --- learning ---------------------------------------------------------------------------------

    def observe(self, frames: np.ndarray, actions: np.ndarray) -> None:
        """Count one episode's transitions."""
        self._memo.clear()
        for before, after, (action, d, (dx, dy, nd), kind) in zip(frames[:-1], frames[1:],
                                                                 transitions(frames, actions)):
            if kind is not None:
                self.motion[(action, d)][(dx, dy, nd)] += 1
                self.entered[kind] += 1
                continue
            self.stay[(action, d)][nd] += 1
            x, y, _ = pose_of(before)
            for ox, oy in _NEIGHBOURS:  # what surrounded the agent when it stayed, and what became of it
                kind = _kind(before, x + ox, y + oy)
                self.stay_kinds[(action, d)][(ox, oy, kind)] += 1
                self.changes[(action, d, ox, oy, kind)][_kind(after, x + ox, y + oy)] += 1

    @property
    def stopped(self) -> Counter:
        """How often the agent stayed where its action's move headed for each kind of cell: that kind stops it."""
        if "stopped" not in self._memo:
            self._memo["stopped"] = self._count_stops()
        return self._memo["stopped"]

    def _count_stops(self) -> Counter:
        out = Counter()
        for (action, d), kinds in self.stay_kinds.items():
            move = self._move(action, d)
            if move is not None:
                for (ox, oy, kind), n in kinds.items():
                    if (ox, oy) == move[:2]:
                        out[kind] += n
        return out

    def _move(self, action: int, heading: int) -> tuple[int, int, int] | None:
        """The most frequent move of ``action`` at ``heading`` (None: it was never seen to move)."""
        key = ("move", action, heading)
        if key not in self._memo:
            seen = self.motion.get((action, heading))
            self._memo[key] = max(seen.items(), key=lambda kv: (kv[1], kv[0]))[0] if seen else None
        return self._memo[key]

    def _stay_heading(self, action: int, heading: int) -> int | None:
        """The most frequent heading ``action`` at ``heading`` ended at when the agent stayed (None: never seen)."""
        key = ("stay", action, heading)
        if key not in self._memo:
            stayed = self.stay.get((action, heading))
            self._memo[key] = max(stayed.items(), key=lambda kv: (kv[1], -kv[0]))[0] if stayed else None
        return self._memo[key]

    @classmethod
    def fit(cls, datasets, agents=None, progress: bool = False) -> "LearnedDynamics":
        """Count every transition of ``datasets`` (paths or :class:`ucap.data.store.Dataset`), of ``agents``
        only when given (names or ids)."""
        from tqdm import tqdm

        from ucap.data.store import open_dataset

        model, sources, level = cls(), [], None
        for data in datasets:
            ds = open_dataset(data) if isinstance(data, (str, Path)) else data
            if level is not None and ds.level != level:
                raise UcapError(f"{ds.path} is a {ds.level} dataset; the others are {level}")
            level = ds.level
            seen = Counter()
            for agent, frames, actions in tqdm(episodes(ds, agents), total=ds.num_episodes, disable=not progress,
                                               desc=f"dynamics {Path(ds.path).name}"):
                model.observe(frames, actions)
                seen[agent] += 1
            sources.append({"path": Path(ds.path).name, "episodes": sum(seen.values()),
                            "agents": sorted(get_embodiment(a).name for a in seen)})
        model.meta = {"level": level, "sources": sources}
        return model

    # --- predicting -------------------------------------------------------------------------------

    def _kinds_seen(self) -> tuple[set, set]:
        """The kinds of cell the agent enters (entered more often than stopped at) and those that stop it."""
        if "kinds" not in self._memo:
            stopped = self.stopped
            self._memo["kinds"] = ({k for k in self.entered if self.entered[k] > stopped[k]},
                                   {k for k, n in stopped.items() if n > 0})
        return self._memo["kinds"]

    def _next(self, kind_at: Callable[[int, int], tuple[int, int]], pose: Pose, action: int) -> Pose | None:
        """:meth:`next_pose`, reading the layout through ``kind_at(x, y)``."""
        x, y, d = pose
        move = self._move(action, d)
        if move is not None:
            enters, stops = self._kinds_seen()
            kind = kind_at(x + move[0], y + move[1])
            if kind in enters:
                return x + move[0], y + move[1], move[2]
            if kind not in stops:
                return None  # a kind nobody walked into or bumped against
        heading = self._stay_heading(action, d)
        return None if heading is None else (x, y, heading)

    def next_pose(self, frame: np.ndarray, pose: Pose, action: int) -> Pose | None:
        """Where ``action`` takes the agent from ``pose`` over ``frame``'s layout (None: unknown)."""
        return self._next(lambda x, y: _kind(frame, x, y), pose, action)

    def enterable(self, frame: np.ndarray) -> np.ndarray:
        width, height = frame.shape[:2]
        enters, _ = self._kinds_seen()
        return np.array([[_kind(frame, x, y) in enters for y in range(height)] for x in range(width)])

    def pose_steps(self, frame: np.ndarray, embodiment: Embodiment) -> PoseSteps:
        x, y, _ = pose_of(frame)
        layout = frame.copy()
        layout[x, y] = under_agent(frame, x, y)  # the search moves the agent: its own cell is floor
        objects, states = layout[..., 0].tolist(), layout[..., 2].tolist()  # a search reads thousands of cells
        width, height = layout.shape[:2]

        def kind_at(i: int, j: int) -> tuple[int, int]:
            return (objects[i][j], states[i][j]) if 0 <= i < width and 0 <= j < height else (-1, 0)

        def step(pose):
            out = []
            for action in embodiment.actions:  # an action unknown at this heading gives None: left out
                nxt = self._next(kind_at, pose, action)
                if nxt is not None and nxt != pose:
                    out.append((action, nxt))
            return out

        return step

    def successor(self, frame: np.ndarray, action: int) -> np.ndarray | None:
        pose = pose_of(frame)  # one step never reads the agent's own cell (a move leaves it): no layout copy
        nxt = self.next_pose(frame, pose, action)
        if nxt is None:
            return None
        out = _with_pose(frame, nxt)
        if nxt[:2] == pose[:2]:  # it stayed: what the action does to the cells around it (a toggle, a door)
            x, y, d = pose
            for ox, oy in _NEIGHBOURS:
                kind = _kind(frame, x + ox, y + oy)
                became = self._change(action, d, ox, oy, kind)
                if became != kind:
                    out[x + ox, y + oy, 0], out[x + ox, y + oy, 2] = became
        return out

    def _change(self, action: int, heading: int, ox: int, oy: int, kind: tuple[int, int]) -> tuple[int, int]:
        """The kind a cell of ``kind`` at ``(ox, oy)`` most often became when ``action`` at ``heading`` left the
        agent in place (``kind`` itself when nothing was seen to change it)."""
        key = ("change", action, heading, ox, oy, kind)
        if key not in self._memo:
            seen = self.changes.get((action, heading, ox, oy, kind))
            self._memo[key] = max(seen.items(), key=lambda kv: (kv[1], kv[0] == kind))[0] if seen else kind
        return self._memo[key]

    # --- what it knows ----------------------------------------------------------------------------

    def known(self, action: int) -> bool:
        """Whether ``action`` has data at every heading."""
        return all((action, d) in self.motion or (action, d) in self.stay for d in range(4))

    def unknown_actions(self, embodiment) -> list[str]:
        """The agent's moves and turns this model has no data for at some heading (learn them from a few of its
        episodes: ``ucap train dynamics --data POOLED,AGENT_EPISODES``); interactions (pickup, toggle...), which
        no GoTo expert needs, are left out."""
        from ucap.core.embodiments import PRIMITIVES

        moving = [PRIMITIVES[a] for a in get_embodiment(embodiment).actions]
        return [p.name for p in moving if (p.move or p.turn or p.face is not None) and not self.known(p.id)]

    def accuracy(self, data, agents=None) -> dict[str, float]:
        """Per agent, the share of ``data``'s transitions whose next pose the model predicts (unknown counts
        as wrong)."""
        from ucap.data.store import open_dataset

        ds = open_dataset(data) if isinstance(data, (str, Path)) else data
        right, total = Counter(), Counter()
        for agent, frames, actions in episodes(ds, agents):
            for before, after, action in zip(frames[:-1], frames[1:], actions):
                x, y, _ = pose = pose_of(before)
                layout = before.copy()
                layout[x, y] = under_agent(before, x, y)
                total[agent] += 1
                right[agent] += int(self.next_pose(layout, pose, int(action)) == pose_of(after))
        return {get_embodiment(a).name: right[a] / total[a] for a in sorted(total)}

    # --- files ------------------------------------------------------------------------------------

    def to_dict(self) -> dict:
        def pairs(table):
            return [[list(key), [[list(k) if isinstance(k, tuple) else k, n] for k, n in c.items()]]
                    for key, c in sorted(table.items()) if c]

        return {"format": FORMAT, "meta": self.meta, "motion": pairs(self.motion), "stay": pairs(self.stay),
                "entered": [[list(k), n] for k, n in sorted(self.entered.items())],
                "stay_kinds": pairs(self.stay_kinds),
                "changes": [[[*key[:4], list(key[4])], [[list(k), n] for k, n in c.items()]]
                            for key, c in sorted(self.changes.items()) if any(k != key[4] for k in c)]}

    @classmethod
    def from_dict(cls, d: dict, source="dynamics") -> "LearnedDynamics":
        if not isinstance(d, dict) or d.get("format") != FORMAT:
            raise UcapError(f"{source} is not a ucap dynamics model (expected format {FORMAT!r})")
        try:
            motion = {_key(k): Counter({_ints(o, 3): _count(n) for o, n in v}) for k, v in d["motion"]}
            stay = {_key(k): Counter({_heading(o): _count(n) for o, n in v}) for k, v in d["stay"]}
            entered = {_ints(k, 2): _count(n) for k, n in d["entered"]}
            stay_kinds = {_key(k): Counter({(*_ints(o[:2], 2), _ints(o[2], 2)): _count(n) for o, n in v})
                          for k, v in d["stay_kinds"]}
            changes = {(*_key(k[:2]), *_ints(k[2:4], 2), _ints(k[4], 2)): Counter({_ints(o, 2): _count(n) for o, n in v})
                       for k, v in d.get("changes", [])}  # (absent from models saved before doors were learned)
            meta = d.get("meta", {})
            if not isinstance(meta, dict) or not isinstance(meta.get("level", ""), (str, type(None))):
                raise ValueError("meta is not what ucap writes")
        except (KeyError, TypeError, ValueError, IndexError) as error:
            raise UcapError(f"{source}: a damaged dynamics model ({type(error).__name__}: {error})") from None
        if any(not (abs(dx) <= 1 and abs(dy) <= 1 and 0 <= nd < 4) for c in motion.values() for dx, dy, nd in c):
            raise UcapError(f"{source}: a damaged dynamics model (a move of more than one cell, or a heading "
                            "outside 0-3)")
        return cls(motion, stay, entered, stay_kinds, meta, changes)

    def save(self, out: str | Path) -> Path:
        """Into the run directory ``out`` (``dynamics.json``, sealed with its digest, written atomically)."""
        from ucap.core.digests import write_json_atomic

        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        return write_json_atomic(out / FILE, self.to_dict())

    @classmethod
    def load(cls, path: str | Path) -> "LearnedDynamics":
        """From a run directory, its ``dynamics.json`` or ``pretrained:<name>``; its digest checked."""
        from ucap.core.digests import DIGEST, note_unverified, read_sealed_json
        from ucap.core.pretrained import resolve

        path = Path(resolve(path, "dynamics"))
        file = path / FILE if path.is_dir() else path
        if not file.is_file():
            raise UcapError(f"no dynamics model at {path} (train one with `ucap train dynamics`)")
        record = read_sealed_json(file, "dynamics model", note=False)
        model = cls.from_dict(record, str(file))
        if not model.motion and not model.stay:
            raise UcapError(f"{file}: the dynamics model knows no action (its tables are empty); train it again")
        if DIGEST not in record:
            note_unverified(file, "tables and level")
        return model

    @property
    def level(self) -> str | None:
        return self.meta.get("level")


def _ints(value, n: int) -> tuple[int, ...]:
    """``value`` as ``n`` ints (a list from the file), else ValueError."""
    if not isinstance(value, (list, tuple)) or len(value) != n or not all(type(v) is int for v in value):
        raise ValueError(f"{value!r:.40} is not {n} integers")
    return tuple(value)


def _key(value) -> tuple[int, int]:
    """A ``(primitive, heading)`` key."""
    action, heading = _ints(value, 2)
    if not 0 <= action < NUM_PRIMITIVES:
        raise ValueError(f"primitive id {action} outside 0..{NUM_PRIMITIVES - 1}")
    return action, _heading(heading)


def _heading(value) -> int:
    if type(value) is not int or not 0 <= value < 4:
        raise ValueError(f"heading {value!r:.20} outside 0-3")
    return value


def _count(value) -> int:
    if type(value) is not int or value < 0:
        raise ValueError(f"count {value!r:.20} is not a non-negative integer")
    return value


def get_dynamics(name: str, model=None) -> Dynamics:
    """``--dynamics`` ``learned`` (the model at ``model``, a path, ``pretrained:<name>`` or a loaded one) or
    ``true`` (the hand-coded table)."""
    if name == "true":
        return TRUE_DYNAMICS
    if name != "learned":
        raise UcapError(f"unknown dynamics {name!r}; choose from {', '.join(DYNAMICS)}")
    if model is None:
        raise UcapError("the default inference plans with a learned dynamics model: give --dynamics-model DIR "
                        "(`ucap train dynamics`, or a pretrained set), or --dynamics true for the hand-coded "
                        "primitive table (true dynamics)")
    return model if isinstance(model, LearnedDynamics) else LearnedDynamics.load(model)


# --- learning a model from datasets ---------------------------------------------------------------

@dataclass(frozen=True)
class DynamicsTrainConfig:
    data: str = option(help="datasets whose transitions it learns from, comma-separated: the pooled training "
                            "data, plus a few episodes of any agent whose primitives no training agent has",
                       metavar="PATH[,PATH...]")
    out: str = option(help="run directory (new or empty)", metavar="DIR")
    val_data: str | None = option(None, "validation datasets, comma-separated: the next-pose accuracy per agent "
                                         "is measured on them and kept with the model", metavar="PATH[,PATH...]")

    def __post_init__(self):
        validate(self)

    def to_dict(self) -> dict:
        return asdict(self)


def _paths(spec: str | None) -> list[str]:
    return [p.strip() for p in (spec or "").split(",") if p.strip()]


def train_dynamics(config: DynamicsTrainConfig, progress: bool = True) -> tuple[Path, dict]:
    """Learn a :class:`LearnedDynamics` from ``config.data`` into ``config.out`` (under its lock); its path and
    its validation accuracy per agent (empty without ``val_data``). Checked first, as every trainer checks:
    datasets named, ``out`` new or empty and outside them, no test layouts, validation data of the training
    data's level and of other layouts."""
    import shutil

    from ucap.core.locks import check_not_inside, check_output, output_lock, refuse_if_locked
    from ucap.data.store import check_training_split, open_dataset, shared_layouts

    data, vals = _paths(config.data), _paths(config.val_data)
    if not data:
        raise UcapError("--data names no dataset: give the datasets whose transitions the model learns from")
    out = check_output(config.out, directory=True)
    check_not_inside(out, {**{"--data": p for p in data}, **{f"--val-data {p}": p for p in vals}})
    refuse_if_locked(out)

    def check_new() -> None:
        if out.exists() and any(out.iterdir()):
            raise UcapError(f"{out} exists and is not an empty directory; choose a new --out")

    check_new()
    train_sets = [open_dataset(p) for p in data]
    for ds in train_sets:
        check_training_split(ds, "--data")
        require_full(ds.observation, "the learned dynamics (cell transitions of whole grids)")
    val_sets = [open_dataset(p) for p in vals]
    for val in val_sets:  # (agents the training data lacks are allowed: how well it transfers to them)
        check_training_split(val, "--val-data")
        if val.level != train_sets[0].level:
            raise UcapError(f"validation data {val.path} is from {val.level}, training data from "
                            f"{train_sets[0].level}")
        shared = shared_layouts(train_sets, val)
        if shared:
            raise UcapError(f"validation data {val.path} shares {shared} layouts with the training data; validate "
                            "on --split val data")
    with output_lock(out):
        check_new()  # again under the lock: another process may have written it meanwhile
        created = not out.exists()
        try:
            model = LearnedDynamics.fit(train_sets, progress=progress)
            accuracy = {}
            for val in val_sets:
                accuracy.update(model.accuracy(val))
            model.meta.update(accuracy=accuracy, train_config=config.to_dict())
            return model.save(out).parent, accuracy
        except BaseException:
            if created:
                shutil.rmtree(out, ignore_errors=True)
            raise
