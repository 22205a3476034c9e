"""Primitive actions, agent embodiments (action spaces) and their registry.

Every agent in ucap lives in the same grid world; agents differ in *which* of
the 19 primitive actions they may use and in what they see (their observation
space, :mod:`ucap.core.observations`: ``full`` by default, ``egocentric`` or
``pixels``). This module is the one place that knows what an agent can do and
see: the environment dynamics and observations, the expert, the action-space
vector used to condition the planner, the IVDs and the policy heads all ask it.

Directions follow minigrid: 0 = east (+x), 1 = south (+y), 2 = west (-x),
3 = north (-y). A move is described relative to the agent's facing, as
``forward * fwd + right * right_vec``; ``left`` is ``right == -1``.

Define your own embodiment in one line, in Python, on the command line or in a file::

    from ucap.core.embodiments import register_embodiment
    knight = register_embodiment("knightish", ["diagonal_left", "diagonal_right", "right", "toggle"])

    ucap expert --level goto --agent 'crab=left_move_no_turn,right_move_no_turn,forward,done'
    ucap expert --level goto --agent 'eye=left,right,forward,done@egocentric'   # what it sees: @OBSERVATION
    ucap expert --level goto --agent crab --embodiments agents.toml    # or UCAP_EMBODIMENTS=agents.toml
    # agents.toml: crab = ["left_move_no_turn", "right_move_no_turn", "forward", "done"]
    # (JSON: {"crab": [...]}); an observation: eye = {actions = ["left", ...], observation = "egocentric"}

and it works with the levels, the expert, the action-space vector, datasets,
IVDs, planners and ``ucap reproduce``. (The command line reads the file and
``UCAP_EMBODIMENTS``; in Python, call :func:`load_embodiments`.)

**Ids.** Datasets store each episode's agent as an int, so an id must mean
the same agent in every process and session, whatever order agents were
defined in: a new agent's id is derived from its name (:func:`user_id`, a
60-bit hash into :data:`USER_IDS`, so any number of names never clash in
practice). Conflicting definitions are a :class:`UcapError`: a name already
defined with other actions, or (astronomically unlikely) two names that get
the same id (rename one). Agents recorded with an older small id (9-31)
keep it wherever their dataset or checkpoint is opened. **Definitions travel**: datasets
(``attrs["embodiments"]``) and checkpoints (``"embodiments"``) record them
and register those of their agents when opened or loaded, and worker
processes (data generation, ``ucap reproduce``'s local and Ray executors),
which may start with a fresh registry, receive :func:`user_embodiments` with
their jobs and pass it to :func:`register_definitions`.
"""

from __future__ import annotations

import hashlib
import json
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np

from ucap.core.errors import UcapError
from ucap.core.observations import FULL, check_observation_name

#: Direction vectors indexed by minigrid direction.
DIR_VECTORS: tuple[tuple[int, int], ...] = ((1, 0), (0, 1), (-1, 0), (0, -1))


@dataclass(frozen=True)
class Primitive:
    """One primitive action.

    ``face`` (absolute direction) is applied first, then ``turn`` (relative),
    then the move ``(forward, right)`` relative to the resulting direction.
    ``interaction`` is one of minigrid's ``pickup``/``drop``/``toggle``.
    """

    id: int
    name: str
    description: str
    turn: int = 0
    face: int | None = None
    move: tuple[int, int] | None = None
    interaction: str | None = None

    @property
    def is_navigation(self) -> bool:
        """Moves and turns: what example trajectories demonstrate."""
        return self.move is not None or self.turn != 0 or self.face is not None


PRIMITIVES: tuple[Primitive, ...] = (
    Primitive(0, "left", "turn left", turn=-1),
    Primitive(1, "right", "turn right", turn=1),
    Primitive(2, "forward", "move to the front cell", move=(1, 0)),
    Primitive(3, "pickup", "minigrid pickup of the front cell", interaction="pickup"),
    Primitive(4, "drop", "minigrid drop onto the front cell", interaction="drop"),
    Primitive(5, "toggle", "minigrid toggle of the front cell (opens doors)", interaction="toggle"),
    Primitive(6, "done", "nothing"),
    Primitive(7, "diagonal_left", "move to front-left, keep direction", move=(1, -1)),
    Primitive(8, "diagonal_right", "move to front-right, keep direction", move=(1, 1)),
    Primitive(9, "right_move", "face east, then try forward", face=0, move=(1, 0)),
    Primitive(10, "down_move", "face south, then try forward", face=1, move=(1, 0)),
    Primitive(11, "left_move", "face west, then try forward", face=2, move=(1, 0)),
    Primitive(12, "up_move", "face north, then try forward", face=3, move=(1, 0)),
    Primitive(13, "turn_around", "turn by 180 degrees", turn=2),
    Primitive(14, "diagonal_backwards_left", "move to back-left, keep direction", move=(-1, -1)),
    Primitive(15, "diagonal_backwards_right", "move to back-right, keep direction", move=(-1, 1)),
    Primitive(16, "left_move_no_turn", "move to the left cell, keep direction", move=(0, -1)),
    Primitive(17, "right_move_no_turn", "move to the right cell, keep direction", move=(0, 1)),
    Primitive(18, "backward", "move to the back cell, keep direction", move=(-1, 0)),
)
NUM_PRIMITIVES = len(PRIMITIVES)


def primitive_features() -> np.ndarray:
    """``(19, 21)`` what each primitive does, not its index: one-hots of its relative turn (-1, 0, +1, +2),
    absolute facing (none, E, S, W, N), forward and sideways steps (-1, 0, +1 each), interaction (none,
    pickup, drop, toggle), and whether it moves at all. Two primitives that move alike get alike codes,
    so an agent made of new combinations of known moves has a meaningful description."""
    rows = []
    for p in PRIMITIVES:
        forward, right = p.move or (0, 0)
        parts = [(p.turn, (-1, 0, 1, 2)), (p.face, (None, 0, 1, 2, 3)), (forward, (-1, 0, 1)), (right, (-1, 0, 1)),
                 (p.interaction, (None, "pickup", "drop", "toggle")), (p.move is not None, (False, True))]
        rows.append(np.concatenate([np.eye(len(values))[values.index(v)] for v, values in parts]))
    return np.stack(rows).astype(np.float32)
PRIMITIVE_BY_NAME = {p.name: p for p in PRIMITIVES}


def primitive(action: int | str) -> Primitive:
    """Look a primitive action up by id or name (True and False are neither)."""
    if not isinstance(action, (int, str, np.integer)) or isinstance(action, bool):
        raise UcapError(f"a primitive action is an id (int) or a name, not {action!r:.40}")
    if isinstance(action, str) and not action.isdigit():
        if action not in PRIMITIVE_BY_NAME:
            raise UcapError(f"unknown primitive action {action!r}; known: {', '.join(PRIMITIVE_BY_NAME)}")
        return PRIMITIVE_BY_NAME[action]
    index = int(action)
    if not 0 <= index < NUM_PRIMITIVES:
        raise UcapError(f"unknown primitive action id {index}; ids are 0..{NUM_PRIMITIVES - 1}")
    return PRIMITIVES[index]


def move_offset(prim: Primitive, direction: int) -> tuple[int, int, int]:
    """(dx, dy, new_direction) of ``prim`` for an agent facing ``direction``.

    ``dx = dy = 0`` for actions that do not move.
    """
    d = prim.face if prim.face is not None else direction
    d = (d + prim.turn) % 4
    if prim.move is None:
        return 0, 0, d
    forward, right = prim.move
    fx, fy = DIR_VECTORS[d]
    rx, ry = DIR_VECTORS[(d + 1) % 4]
    return forward * fx + right * rx, forward * fy + right * ry, d


@dataclass(frozen=True)
class Embodiment:
    """An agent type: a name, the primitive actions it may use (in order) and what it sees.

    The order of ``actions`` is the order of the agent's local action indices
    (used by per-agent model heads) and the expert's tie-breaking order.
    ``observation`` names its observation space (:data:`ucap.core.observations.OBSERVATIONS`).
    """

    id: int
    name: str
    actions: tuple[int, ...]
    observation: str = FULL

    @property
    def action_set(self) -> frozenset[int]:
        return frozenset(self.actions)

    def action_vector(self) -> np.ndarray:
        """Binary vector over the 19 primitives (1 = legal): the planner's conditioning."""
        vec = np.zeros(NUM_PRIMITIVES, dtype=np.float32)
        vec[list(self.actions)] = 1.0
        return vec

    @property
    def navigation_actions(self) -> tuple[int, ...]:
        """Legal moves and turns (no pickup/drop/toggle/done), in the agent's order."""
        return tuple(a for a in self.actions if PRIMITIVES[a].is_navigation)

    def local_index(self, action: int) -> int:
        """Index of a global primitive id in this agent's action list."""
        return self.actions.index(action)

    def to_dict(self) -> dict:
        """The definition datasets, checkpoints and stage keys record: ``observation`` only when it is not
        ``full``, so that every full-view agent's record (and every key hashing one) is what it was."""
        d = {"id": self.id, "name": self.name, "actions": list(self.actions),
             "action_names": [PRIMITIVES[a].name for a in self.actions]}
        return d if self.observation == FULL else {**d, "observation": self.observation}

    def definition(self) -> str:
        """``NAME=PRIMITIVE,...[@OBSERVATION]``: what defines this agent on a command line."""
        seen = "" if self.observation == FULL else f"@{self.observation}"
        return f"{self.name}={_names(self.actions)}{seen}"


_REGISTRY: dict[int, Embodiment] = {}
_ALIASES: dict[str, int] = {}

#: ids of the paper's eight agents (0-5 train, 6-7 held out).
PAPER_AGENTS = tuple(range(8))
IN_DISTRIBUTION = tuple(range(6))
OUT_OF_DISTRIBUTION = (6, 7)
#: ids of new agents: 60-bit hashes of their names above 2**32, past the built-in (0-8), procedural (1000-31999)
#: and older user ids (9-31, which datasets and checkpoints recorded and keep), so that any number of them never
#: clash in practice (1,000 names: a clash once in about 10**12 sets). Models with a fixed agent table map
#: them to rows (:func:`ucap.models.il.agent_row`).
USER_IDS = range(1 << 32, (1 << 32) + (1 << 60))
_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_-]*")  # also a file and directory name (crab-train.zarr, ivd/crab)


def user_id(name: str) -> int:
    """The id of a new agent named ``name``: a hash of the name, the same in every process and session."""
    return USER_IDS[int(hashlib.sha256(name.encode()).hexdigest()[:15], 16)]


def _names(actions: Iterable[int]) -> str:
    return ",".join(PRIMITIVES[a].name for a in actions)


def register_embodiment(name: str, actions: Iterable[int | str], id: int | None = None,
                        aliases: Iterable[str] = (), observation: str = FULL) -> Embodiment:
    """Register a new embodiment from a name, its primitive actions (ids or names) and its observation
    space (``full``, ``egocentric`` or ``pixels``: :mod:`ucap.core.observations`).

    Returns the :class:`Embodiment`; its id is :func:`user_id` of its name unless given.
    Re-registering an identical embodiment is a no-op, so modules, files, datasets and
    checkpoints that define the same agent can all be loaded (e.g. by worker processes).
    """
    if not isinstance(name, str) or not _NAME.fullmatch(name) or name in PRIMITIVE_BY_NAME:
        raise UcapError(f"invalid embodiment name {name!r}: use letters, digits, '_' and '-' (not first), and "
                        "not a primitive action's name; define an agent as NAME=PRIMITIVE,PRIMITIVE,...")
    ids = tuple(primitive(a).id for a in actions)
    check_observation_name(observation, name)
    if not ids:
        raise UcapError(f"embodiment {name!r} needs at least one action")
    if len(set(ids)) != len(ids):
        raise UcapError(f"embodiment {name!r} lists an action twice: {list(ids)}")
    if name in _ALIASES:
        existing = _REGISTRY[_ALIASES[name]]
        if existing.actions == ids and existing.observation == observation and (id is None or id == existing.id):
            return existing
        new = Embodiment(user_id(name) if id is None else id, name, ids, observation)
        raise UcapError(f"agent {name!r} is already defined as {existing.definition().partition('=')[2]} (id "
                        f"{existing.id}), not as {new.definition().partition('=')[2]} (id {new.id})")
    if id is None:
        id = user_id(name)
    if id in _REGISTRY:
        raise UcapError(f"embodiment id {id} of {name!r} is taken by {_REGISTRY[id].name!r}; rename one of them "
                        "(a new agent's id comes from its name)")
    emb = Embodiment(id=id, name=name, actions=ids, observation=observation)
    _REGISTRY[id] = emb
    for alias in (name, *aliases):
        _ALIASES[alias] = id
    return emb


def register_definitions(definitions: Iterable[dict]) -> None:
    """Register embodiments as :meth:`Embodiment.to_dict` records them (:func:`user_embodiments`, a
    dataset's or a checkpoint's table); known ones are a no-op, conflicting ones a UcapError."""
    for d in definitions:
        register_embodiment(d["name"], d["actions"], id=d["id"], observation=d.get("observation", FULL))


def user_embodiments() -> list[dict]:
    """The agents registered in this process beyond the built-in ones, for :func:`register_definitions`
    in a worker process."""
    return [e.to_dict() for e in all_embodiments() if e.id not in _BUILT_IN]


def load_embodiments(path: str | Path) -> list[Embodiment]:
    """Register the agents of an embodiments file: TOML (``crab = ["forward", "right"]``) or JSON
    (``{"crab": ["forward", "right"]}``), one entry per agent, its primitive actions by name or id; an agent
    that does not see the full grid is a table, ``eye = {actions = [...], observation = "egocentric"}``."""
    path = Path(path)
    kind = path.suffix.lower().lstrip(".")
    if kind not in ("toml", "json"):
        raise UcapError(f"embodiments file {path}: name it *.toml or *.json")
    try:
        text = path.read_text()
        table = tomllib.loads(text) if kind == "toml" else json.loads(text)
    except OSError as error:
        raise UcapError(f"cannot read embodiments file {path}: {error.strerror or error}") from None
    except ValueError as error:  # TOMLDecodeError and JSONDecodeError
        raise UcapError(f"embodiments file {path} is not valid {kind.upper()}: {error}") from None
    def actions_of(v):
        return v.get("actions") if isinstance(v, dict) and set(v) <= {"actions", "observation"} else v

    if not isinstance(table, dict) or not all(isinstance(actions_of(v), list) and all(
            isinstance(a, (str, int)) for a in actions_of(v)) for v in table.values()):
        raise UcapError(f"embodiments file {path}: expected one entry per agent, NAME = [PRIMITIVE, ...] or "
                        "NAME = {actions = [PRIMITIVE, ...], observation = \"egocentric\"}")
    try:
        return [register_embodiment(name, actions_of(v), observation=v.get("observation", FULL)
                                    if isinstance(v, dict) else FULL) for name, v in table.items()]
    except UcapError as error:
        raise UcapError(f"embodiments file {path}: {error}") from None


def get_embodiment(agent: int | str | Embodiment) -> Embodiment:
    """Accept an agent by :class:`Embodiment`, id (int or digit string), name, or definition
    ``NAME=PRIMITIVE,PRIMITIVE,...[@OBSERVATION]`` (registered, see :func:`register_embodiment`; the
    observation space is ``full`` unless ``@egocentric`` or ``@pixels`` ends the definition)."""
    if isinstance(agent, Embodiment):
        return agent
    if isinstance(agent, bool):
        raise UcapError(f"an agent is a name, an id or a definition, not {agent!r}")
    if isinstance(agent, (int, np.integer)) or (isinstance(agent, str) and agent.strip().isdigit()):
        index = int(agent)
        if index not in _REGISTRY:
            raise UcapError(f"unknown agent id {index}; known ids: {sorted(_REGISTRY)}")
        return _REGISTRY[index]
    if isinstance(agent, str) and "=" in agent:
        name, _, actions = agent.partition("=")
        actions, at, observation = actions.partition("@")
        return register_embodiment(name.strip(), [a.strip() for a in actions.split(",") if a.strip()],
                                   observation=observation.strip() if at else FULL)
    if isinstance(agent, str) and agent in _ALIASES:
        return _REGISTRY[_ALIASES[agent]]
    known = ", ".join(f"{e.id}={e.name}" for e in all_embodiments())
    raise UcapError(f"unknown agent {agent!r}; known agents: {known} (or define one: "
                    "NAME=PRIMITIVE,PRIMITIVE,...[@OBSERVATION])")


def all_embodiments() -> list[Embodiment]:
    return [_REGISTRY[i] for i in sorted(_REGISTRY)]


def parse_agents(spec: str | int | Iterable[int | str]) -> list[Embodiment]:
    """Agents named on a command line: ``all`` (the paper's 8 agents), or a comma list of names, ids
    and definitions (a definition ``NAME=PRIMITIVE,...[@OBSERVATION]`` takes the primitive names that
    follow it, the last one possibly ending in ``@OBSERVATION``).

    On the command line ``all`` means *every paper agent* (ids 0-7); the union
    embodiment (id 8, also named ``all`` in the registry) is chosen there by
    its id ``8`` or its alias ``union``.
    """
    if isinstance(spec, str):
        if spec.strip() == "all":
            return [get_embodiment(i) for i in PAPER_AGENTS]
        items = []
        for item in (s.strip() for s in spec.split(",")):
            defining = items and "=" in items[-1] and "@" not in items[-1]  # "@OBSERVATION" ends a definition
            if defining and item.partition("@")[0] in PRIMITIVE_BY_NAME:
                items[-1] += "," + item
            elif item:
                items.append(item)
    elif isinstance(spec, (int, np.integer)):
        items = [spec]
    else:
        items = list(spec)
    if not items:
        raise UcapError("no agent given")
    return [get_embodiment(s) for s in items]


def embodiment_table() -> str:
    """The registry as JSON (stored in dataset and checkpoint metadata)."""
    return json.dumps([e.to_dict() for e in all_embodiments()])


# The paper's agents, in the reference's action order (the authors' code).
STANDARD = register_embodiment("standard", [0, 1, 2, 3, 4, 5, 6], id=0)
NO_LEFT = register_embodiment("no_left", [1, 2, 3, 4, 5, 6], id=1)
NO_RIGHT = register_embodiment("no_right", [0, 2, 3, 4, 5, 6], id=2)
DIAGONAL = register_embodiment("diagonal", [0, 1, 2, 3, 4, 5, 6, 7, 8], id=3)
WSAD = register_embodiment("wsad", [9, 10, 11, 12, 3, 4, 5, 6], id=4)
DIR8 = register_embodiment("dir8", [17, 18, 16, 2, 14, 15, 8, 7, 1, 3, 4, 5, 6], id=5)
LEFT_RIGHT = register_embodiment("left_right", [16, 17, 1, 3, 4, 5, 6], id=6)
ALL_DIAGONAL = register_embodiment("all_diagonal", [1, 17, 14, 15, 8, 7, 3, 4, 5, 6], id=7)
UNION = register_embodiment("all", range(NUM_PRIMITIVES), id=8, aliases=("union",))
_BUILT_IN = frozenset(_REGISTRY)
