"""One agent for one environment, for a plain Gymnasium loop::

    import gymnasium, ucap

    env = gymnasium.make("ucap/GoToDistractor-v0", agent="wsad")
    agent = ucap.load_agent("pretrained:goto-distractor", embodiment="wsad")
    obs, _ = env.reset(seed=3)
    agent.reset()                     # a new episode (automatic when act is given the env)
    done = False
    while not done:
        obs, reward, terminated, truncated, info = env.step(agent.act(obs))
        done = terminated or truncated

It wraps the controllers of :mod:`ucap.act.methods` (built by
:func:`ucap.act.methods.build_method`, with :class:`ucap.act.methods.InferenceConfig`'s
measured-best defaults) around a batch of one env, so it plans and acts
exactly as ``ucap evaluate`` does. The UCAP agent and IL policies only need
the agent's embodiment, given once to :func:`load_agent`; the expert and the
oracle planner read the simulator's state, so they need the env itself:
``agent.act(obs, env)``. Given the env, ``act`` also starts a new episode by
itself when the env has just been reset (its ``step_count`` is 0).
"""

from __future__ import annotations

import re
from contextlib import contextmanager
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
from minigrid.core.constants import COLOR_NAMES, COLOR_TO_IDX, OBJECT_TO_IDX

from ucap.core.embodiments import Embodiment, get_embodiment
from ucap.core.errors import UcapError
from ucap.core.grid import AGENT, MAX_COLOR, MAX_OBJECT, MAX_STATE
from ucap.core.observations import frame_shape


@dataclass(frozen=True)
class _Body:
    """What the UCAP and IL controllers read of an env (``env.unwrapped.embodiment``), when there is no env."""

    embodiment: Embodiment

    @property
    def unwrapped(self) -> "_Body":
        return self


#: GoTo's instructions: ``go to the|a COLOUR TYPE`` (what :func:`check_observation` accepts).
MISSION = re.compile(rf"go to (?:the|a) ({'|'.join(COLOR_NAMES)}) (ball|box|key|door)")


@lru_cache(maxsize=None)
def level_grid(level: str) -> tuple[int, int]:
    """A level's grid (width, height): the one thing about an observation a model cannot take otherwise."""
    from ucap.world.envs import make_env

    env = make_env(level).unwrapped
    return env.width, env.height


def check_observation(obs, level: str | None, env=None, observation: str = "full") -> None:
    """A :class:`UcapError` saying what is wrong with ``obs``, unless it is an observation of ``level``'s grid
    size (or ``env``'s), with any number of objects (more or fewer distractors are the model's business,
    as upstream minigrid's GoToLocal levels have): the keys
    ``image`` (``(W, H, 3)`` uint8 minigrid codes, one agent cell), ``direction`` (0-3, the agent cell's)
    and ``mission``, which must be a GoTo instruction (:data:`MISSION`) naming an object of the grid:
    any other text is refused, since no model was trained on it. A partial-view agent's ``image`` is its own
    view (``observation``: :func:`ucap.core.observations.frame_shape`), with no agent cell to check."""
    if not isinstance(obs, dict) or not {"image", "direction", "mission"} <= obs.keys():
        got = sorted(obs) if isinstance(obs, dict) else type(obs).__name__
        raise UcapError(f"an observation is a dict with image, direction and mission (the env's); got {got}")
    image, direction, mission = obs["image"], obs["direction"], obs["mission"]
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        what = f"{image.dtype} {image.shape}" if isinstance(image, np.ndarray) else type(image).__name__
        raise UcapError(f"obs['image'] must be a (width, height, 3) uint8 array of minigrid codes, not {what}")
    grid = level_grid(level) if level is not None else None
    if env is not None:
        grid = (env.unwrapped.width, env.unwrapped.height)
    if observation != "full":
        _check_view(image, direction, mission, frame_shape(observation, grid or (0, 0)), observation)
        return
    if grid is not None and image.shape[:2] != grid:
        raise UcapError(f"obs['image'] is {image.shape[0]}x{image.shape[1]}, but {level or 'the env'} is "
                        f"{grid[0]}x{grid[1]}")
    cells = image[image[..., 0] != AGENT]  # the agent's cell holds its direction as its state
    for channel, (name, top) in enumerate((("object", MAX_OBJECT), ("colour", MAX_COLOR), ("state", MAX_STATE))):
        if len(cells) and cells[:, channel].max() > top:
            raise UcapError(f"obs['image'] has {name} code {cells[:, channel].max()}, past minigrid's {top}")
    agents = np.argwhere(image[..., 0] == AGENT)
    if len(agents) != 1:
        raise UcapError(f"obs['image'] must hold one agent cell, not {len(agents)}")
    if not isinstance(direction, (int, np.integer)) or isinstance(direction, bool) or not 0 <= direction < 4:
        raise UcapError(f"obs['direction'] must be an int 0-3 (east, south, west, north), not {direction!r}")
    if image[(*agents[0], 2)] != direction:
        raise UcapError(f"obs['direction'] {direction} is not the direction in the agent's cell "
                        f"({image[(*agents[0], 2)]})")
    words = MISSION.fullmatch(mission) if isinstance(mission, str) else None
    if words is None:
        raise UcapError(f"obs['mission'] must be a GoTo instruction, 'go to the|a COLOUR ball|box|key|door', not "
                        f"{mission!r}")
    if not _names_object(image, mission):
        raise UcapError(f"obs['mission'] {mission!r} names no object of the grid")


def _names_object(image: np.ndarray, mission: str) -> bool:
    """Whether the grid holds the object a GoTo ``mission`` (:data:`MISSION`) names."""
    words = MISSION.fullmatch(mission)
    return bool(((image[..., 0] == OBJECT_TO_IDX[words[2]]) & (image[..., 1] == COLOR_TO_IDX[words[1]])).any())


def _check_view(image: np.ndarray, direction, mission, shape: tuple, observation: str) -> None:
    """:func:`check_observation` of a partial view: its shape, the compass and the instruction."""
    if image.shape != shape:
        raise UcapError(f"obs['image'] is {image.shape}, but the {observation} view is {shape}")
    if not isinstance(direction, (int, np.integer)) or isinstance(direction, bool) or not 0 <= direction < 4:
        raise UcapError(f"obs['direction'] must be an int 0-3 (east, south, west, north), not {direction!r}")
    if not isinstance(mission, str) or MISSION.fullmatch(mission) is None:
        raise UcapError(f"obs['mission'] must be a GoTo instruction, 'go to the|a COLOUR ball|box|key|door', not "
                        f"{mission!r}")


@contextmanager
def _torch_threads(threads: int | None):
    """torch on ``threads`` intra-op threads for a while (None: as it is). Switching costs well under a
    microsecond, while a network on one grid split over two threads waits for a core at every layer: on a
    machine whose other core is busy, that wait made one act 12 times slower."""
    if threads is None:
        yield
        return
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


class Agent:
    """``act(obs[, env]) -> action``: a global primitive id, legal for ``embodiment``; ``obs`` is checked
    first (:func:`check_observation`) against ``level``, the level its models were trained on.

    Given a vector env's batch of observations (``obs['image']`` of shape ``(N, W, H, 3)``), ``act(obs,
    done=...)`` returns ``N`` actions, planning for all the envs that need a plan in one batch. ``done`` is
    the last step's ``terminated | truncated``: under gymnasium's default autoreset (``NEXT_STEP``) those envs
    ignore this step's action and restart, so they get ``done`` (a no-op) and begin a new episode at the next
    call.

    ``threads``: torch's intra-op threads while acting (default None: 1 on one observation, which is too
    small to share, and torch's own setting, ``torch.set_num_threads``, on a batch)."""

    def __init__(self, method, embodiment: Embodiment, needs_env: bool, level: str | None = None,
                 diagnose: bool = False, threads: int | None = None):
        from ucap.act.methods import PlanningController

        self.method, self.embodiment, self.needs_env, self.level = method, embodiment, needs_env, level
        self.threads = threads
        self.name = method.name
        self.controller = method.make()
        if not diagnose and isinstance(self.controller, PlanningController):
            self.controller.without_diagnostics()
        self._started = False
        self._fresh = None  # per env of a vector env: begins a new episode at the next act
        self._map = None  # a full-view model acting on raw 7x7 views: what the agent has seen (ucap.act.viewmap)
        self.view_dynamics = None  # the dynamics model that map reckons with when the method has none (IL)

    def reset(self) -> None:
        """The next ``act`` starts a new episode (plans and queued actions are dropped), in every env."""
        self._started, self._fresh = False, None
        if self._map is not None:
            self._map.reset()

    def act(self, obs: dict, env=None, done=None):
        """The action for ``obs`` (the env's observation dict); ``env`` is needed by the expert and oracle.
        A batch of observations (a vector env's) gives an array of actions (see the class docstring)."""
        if isinstance(obs, dict) and isinstance(obs.get("image"), np.ndarray) and obs["image"].ndim == 4:
            return self._act_batch(obs, env, done)
        if done is not None:
            raise UcapError("done= is for a vector env's batch of observations; one env's loop calls "
                            "agent.reset() at a new episode")
        if env is None and self.needs_env:
            raise UcapError(f"the {self.name} agent reads the simulator: call agent.act(obs, env)")
        if env is not None and env.unwrapped.embodiment.id != self.embodiment.id:
            raise UcapError(f"this agent acts for {self.embodiment.name!r}, the env's agent is "
                            f"{env.unwrapped.embodiment.name!r}")
        if self._is_raw_view(obs):
            return self._act_on_view(obs, env)
        return self._act_one(obs, env)

    def _act_one(self, obs: dict, env) -> int:
        check_observation(obs, self.level, env, self.embodiment.observation)
        view = [env if env is not None else _Body(self.embodiment)]
        with _torch_threads(self.threads or 1):
            if not self._started or (env is not None and env.unwrapped.step_count == 0):
                self.controller.begin(view, [obs])
                self._started = True
            return int(self.controller.act(view, [obs], np.ones(1, dtype=bool))[0])

    def _is_raw_view(self, obs) -> bool:
        """A full-view model given minigrid's raw 7x7 view (``gymnasium.make("BabyAI-...")`` without
        ``FullyObsWrapper``: no agent cell) of a level whose grid is not 7x7."""
        image = obs.get("image") if isinstance(obs, dict) else None
        return (self.embodiment.observation == "full" and isinstance(image, np.ndarray)
                and image.shape == frame_shape("egocentric", (0, 0)) and self.level is not None
                and level_grid(self.level) != image.shape[:2]
                and not (image[..., 0] == AGENT).any())  # a 7x7 level's full grid has the agent's cell

    def _act_on_view(self, obs: dict, env) -> int:
        """Act on a raw view through the map of what the agent has seen (:class:`ucap.act.viewmap.ViewMap`)."""
        from ucap.act.viewmap import ViewMap

        _check_view(obs["image"], obs["direction"], obs["mission"], frame_shape("egocentric", (0, 0)), "raw")
        if self._map is None:
            from ucap.world.envs.levels import get_level

            if get_level(self.level).name not in ("goto", "goto-distractor"):
                raise UcapError(f"a raw 7x7 view is placed in the room by the walls it shows, which works in the "
                                f"one-room levels (goto, goto-distractor), not {self.level}: give the full grid "
                                "(minigrid's FullyObsWrapper)")
            dynamics = self.method.dynamics
            if dynamics is None and self.view_dynamics is not None:  # an IL policy: its set's learned dynamics
                from ucap.models.dynamics import get_dynamics
                dynamics = get_dynamics("learned", self.view_dynamics)
            self._map = ViewMap(level_grid(self.level), self.embodiment, dynamics)
        frame = self._map.observe(obs)
        if frame is None or not _names_object(frame, obs["mission"]):  # the scripted search: turn in place
            if self._map.turn is None:
                raise UcapError(f"agent {self.embodiment.name!r} cannot turn, so it cannot look for the mission's "
                                "object in a raw 7x7 view: give the full grid (minigrid's FullyObsWrapper)")
            action = self._map.turn
        else:
            action = self._act_one({"image": frame, "direction": int(obs["direction"]), "mission": obs["mission"]},
                                   env)
        self._map.acted(action, obs["direction"])
        return action

    def _act_batch(self, obs: dict, env, done) -> np.ndarray:
        if self.needs_env or env is not None:
            raise UcapError(f"the {self.name} agent reads the simulator: a vector env's batch is for the UCAP "
                            "agent and IL policies (`ucap evaluate` runs the expert and oracles)")
        n = len(obs["image"])
        if not {"direction", "mission"} <= obs.keys() or len(obs["direction"]) != n or len(obs["mission"]) != n:
            raise UcapError(f"a batch of observations has image, direction and mission for each of its {n} envs")
        done = np.zeros(n, dtype=bool) if done is None else np.asarray(done, dtype=bool).reshape(-1)
        if len(done) != n:
            raise UcapError(f"done has {len(done)} entries, the batch {n} envs")
        each = [{"image": obs["image"][i], "direction": int(obs["direction"][i]), "mission": obs["mission"][i]}
                for i in range(n)]
        views = [_Body(self.embodiment)] * n
        if self._fresh is None or len(self._fresh) != n:  # the first batch, or another vector env
            self._fresh = np.ones(n, dtype=bool)
        for i in np.flatnonzero(~done):  # a done env's observation ends its episode: it is not acted on
            check_observation(each[i], self.level, observation=self.embodiment.observation)
        fresh = self._fresh & ~done
        self._fresh = done | (self._fresh & ~fresh)
        with _torch_threads(self.threads):
            if fresh.all():
                self.controller.begin(views, each)
            elif fresh.any():
                self.controller.begin(views, each, np.flatnonzero(fresh))
            return self.controller.act(views, each, ~done)

    @property
    def diagnostics(self):
        """Plan diagnostics so far (:class:`ucap.act.methods.Diagnostics`; None for methods that do not plan).
        An agent from :func:`load_agent` counts plans only, unless it was loaded with ``diagnose=True``."""
        return self.controller.diagnostics


def _level_of(model, kind: str) -> str:
    """The level a planner or policy (``kind``) was trained on (from its manifest or checkpoint), so callers
    need not say it."""
    from ucap.core.pretrained import PREFIX, is_pretrained, manifest
    from ucap.core.runtime import load_checkpoint

    if is_pretrained(model):
        level = manifest(model[len(PREFIX):]).get("level")
        if not isinstance(level, str):
            raise UcapError(f"{model}: its manifest names no level; reinstall ucap")
        return level
    from ucap.models.il import CHECKPOINT_FORMAT as POLICY
    from ucap.models.planner.checkpoint import CHECKPOINT_FORMAT as PLANNER

    path = Path(model)
    return load_checkpoint(path / "best.pt" if path.is_dir() else path, PLANNER if kind == "planner" else POLICY)["level"]


def load_agent(planner=None, *, embodiment, ivd=None, policy=None, expert: bool = False,
               oracle_planner: bool = False, dynamics_model=None, inference=None, seed: int = 0,
               diagnose: bool = False, threads: int | None = None) -> Agent:
    """An :class:`Agent` for ``embodiment`` (name or id), from exactly one method, as ``ucap evaluate``
    takes them:

    * ``planner`` (a run directory, a checkpoint or ``pretrained:<name>``) + ``ivd`` (an IVD directory;
      default: the planner's own set when it is ``pretrained:<name>``): UCAP;
    * ``policy`` (an IL run directory or ``pretrained:<name>``): the imitation-learning baseline;
    * ``expert=True``: the shortest-path expert; ``oracle_planner=True`` + ``ivd``: the expert's frames
      labelled by the IVDs. These two need ``act(obs, env)``.

    ``inference`` (:class:`ucap.act.methods.InferenceConfig`, default: the measured best on the planner's level) says
    how UCAP plans; ``dynamics_model`` is the learned dynamics it snaps plans with (default: the pretrained
    set's, or one learned from the planner's training data; :func:`ucap.act.methods.method_dynamics`).
    ``diagnose=True`` scores every planned transition as ``ucap evaluate`` does (valid, static, feasible:
    :attr:`Agent.diagnostics`); off by default, as those checks cost about as much as labelling the plan.
    ``threads``: torch's threads while acting (None: 1 on one observation, torch's own on a batch; :class:`Agent`).
    """
    from ucap.act.methods import PlanningController, build_method, get_inference
    from ucap.core.pretrained import is_pretrained

    emb = get_embodiment(embodiment)
    if planner is not None and ivd is None and is_pretrained(planner):
        ivd = planner
    level = _level_of(planner, "planner") if planner is not None else None
    inference = inference or get_inference("efficient", level)
    method = build_method(level, planner=planner, ivd=ivd, policy=policy, expert=expert,
                          oracle_planner=oracle_planner, dynamics_model=dynamics_model, inference=inference,
                          seed=seed)
    checked = level if level is not None else _level_of(policy, "policy") if policy is not None else None
    agent = Agent(method, emb, needs_env=expert or oracle_planner, level=checked, diagnose=diagnose,
                  threads=threads)
    agent.view_dynamics = dynamics_model or (policy if policy is not None and is_pretrained(policy) else None)
    if (isinstance(agent.controller, PlanningController) and emb.id not in agent.controller.ivds
            and inference.label == "ivd"):
        raise UcapError(f"no IVD for agent {emb.name!r} in {ivd}")
    return agent
