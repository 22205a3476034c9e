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

It wraps the controllers of :mod:`ucap.methods` (built by
:func:`ucap.methods.build_method`, with :class:`ucap.methods.InferenceConfig`'s
measured-best defaults) around a batch of one env, so it plans and acts
exactly as ``ucap evaluate`` does. The UCAP agent and IL policies only need
the agent's embodiment, given once to :func:`load_agent`; the expert and the
oracle planner read the simulator's state, so they need the env itself:
``agent.act(obs, env)``. Given the env, ``act`` also starts a new episode by
itself when the env has just been reset (its ``step_count`` is 0).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ucap.embodiments import Embodiment, get_embodiment
from ucap.errors import UcapError


@dataclass(frozen=True)
class _Body:
    """What the UCAP and IL controllers read of an env (``env.unwrapped.embodiment``), when there is no env."""

    embodiment: Embodiment

    @property
    def unwrapped(self) -> "_Body":
        return self


class Agent:
    """``act(obs[, env]) -> action``: a global primitive id, legal for ``embodiment``."""

    def __init__(self, method, embodiment: Embodiment, needs_env: bool):
        self.method, self.embodiment, self.needs_env = method, embodiment, needs_env
        self.name = method.name
        self.controller = method.make()
        self._started = False

    def reset(self) -> None:
        """The next ``act`` starts a new episode (plans and queued actions are dropped)."""
        self._started = False

    def act(self, obs: dict, env=None) -> int:
        """The action for ``obs`` (the env's observation dict); ``env`` is needed by the expert and oracle."""
        if env is None and self.needs_env:
            raise UcapError(f"the {self.name} agent reads the simulator: call agent.act(obs, env)")
        if env is not None and env.unwrapped.embodiment.id != self.embodiment.id:
            raise UcapError(f"this agent acts for {self.embodiment.name!r}, the env's agent is "
                            f"{env.unwrapped.embodiment.name!r}")
        view = [env if env is not None else _Body(self.embodiment)]
        if not self._started or (env is not None and env.unwrapped.step_count == 0):
            self.controller.begin(view, [obs])
            self._started = True
        return int(self.controller.act(view, [obs], np.ones(1, dtype=bool))[0])

    @property
    def diagnostics(self):
        """Plan diagnostics so far (:class:`ucap.methods.Diagnostics`; None for methods that do not plan)."""
        return self.controller.diagnostics


def _level_of(planner) -> str:
    """The level a planner was trained on (from its manifest or checkpoint), so callers need not say it."""
    from ucap.pretrained import PREFIX, is_pretrained, manifest

    if is_pretrained(planner):
        return manifest(planner[len(PREFIX):])["level"]
    from ucap.planner.checkpoint import load_checkpoint

    path = Path(planner)
    return load_checkpoint(path / "best.pt" if path.is_dir() else path)["level"]


def load_agent(planner=None, *, embodiment, ivd=None, policy=None, expert: bool = False,
               oracle_planner: bool = False, dynamics_model=None, inference=None, seed: int = 0) -> Agent:
    """An :class:`Agent` for ``embodiment`` (name or id), from exactly one method, as ``ucap evaluate``
    takes them:

    * ``planner`` (a run directory, a checkpoint or ``pretrained:<name>``) + ``ivd`` (an IVD directory;
      default: the planner's own set when it is ``pretrained:<name>``): UCAP;
    * ``policy`` (an IL run directory or ``pretrained:<name>``): the imitation-learning baseline;
    * ``expert=True``: the shortest-path expert; ``oracle_planner=True`` + ``ivd``: the expert's frames
      labelled by the IVDs. These two need ``act(obs, env)``.

    ``inference`` (:class:`ucap.methods.InferenceConfig`, default: the measured best on the planner's level) says
    how UCAP plans; ``dynamics_model`` is the learned dynamics it snaps plans with (default: the pretrained
    set's, or one learned from the planner's training data; :func:`ucap.methods.method_dynamics`).
    """
    from ucap.methods import PlanningController, build_method, get_inference
    from ucap.pretrained import is_pretrained

    emb = get_embodiment(embodiment)
    if planner is not None and ivd is None and is_pretrained(planner):
        ivd = planner
    level = _level_of(planner) if planner is not None else None
    inference = inference or get_inference("efficient", level)
    method = build_method(level, planner=planner, ivd=ivd, policy=policy, expert=expert,
                          oracle_planner=oracle_planner, dynamics_model=dynamics_model, inference=inference,
                          seed=seed)
    agent = Agent(method, emb, needs_env=expert or oracle_planner)
    if isinstance(agent.controller, PlanningController) and emb.id not in agent.controller.ivds:
        raise UcapError(f"no IVD for agent {emb.name!r} in {ivd}")
    return agent
