"""How a method acts: its inference settings, its controllers, and the one factory that builds it.

:class:`InferenceConfig` is the one source of the planner's inference options
(``ucap evaluate``, ``ucap render``, the controllers and the reproduction
presets all take it). Its defaults are the measured best on 8x8 levels
(docs/experiments/planner-ablations.md); :data:`INFERENCE_PRESETS` keeps the
paper's protocol one flag away (``--inference reference``).

A controller (:class:`Controller`) drives a batch of environments of one agent::

    controller.begin(envs, obs)                 # new episodes
    actions = controller.act(envs, obs, active) # one global primitive id per env (ignored where not active)
    controller.diagnostics                      # plan counts, None for methods that do not plan

The UCAP agent plans ``horizon`` frames for every env whose queue is empty
(batched through the planner), optionally snaps them (``snap``, :mod:`ucap.act.snap`), labels the
transitions ``x0 -> p1 -> p2 -> p3`` with the agent's IVD and queues the
actions; the first ``execute`` run open loop, then it replans::

    real   x0 ──a0──> x1 ──a1──> x2 ──a2──> x3 (replan here)
    plan   x0    p1        p2        p3       a_k = IVD(p_k, p_{k+1}), p_0 = x0

The oracle-planner agent does the same with the expert's true next frames
instead of a diffusion model, which validates the IVDs and the harness alone.
Every planned transition is scored by :mod:`ucap.act.snap`.
"""

from __future__ import annotations

import copy
import sys
from collections import deque
from dataclasses import asdict, dataclass, field, replace
from typing import Callable, Protocol, runtime_checkable

import numpy as np

from ucap.act import snap
from ucap.act.label import LABELLERS, DynamicsLabeller
from ucap.act.snap import SNAPS, needs_dynamics, snap_help, snap_plans
from ucap.core.errors import UcapError
from ucap.core.grid import DONE
from ucap.core.options import option, validate
from ucap.core.runtime import DEVICE_HELP, PRECISION_HELP, PRECISIONS, resolve_device
from ucap.core.pretrained import is_pretrained
from ucap.models.dynamics import DYNAMICS, Dynamics, get_dynamics
from ucap.models.planner.edm import SAMPLERS
from ucap.models.planner.model import HORIZON
from ucap.world import frames
from ucap.world.expert import expert_plan

#: How one of several candidate plans is chosen (:mod:`ucap.act.steer`).
CHOICES = ("vote", "route", "grounded")


#: Bounds of a plan's cost: network evaluations per plan (the reference's heun 64 is 127) and candidate plans
#: per replanning (each one more batch of the planner's memory), past which a request never finishes or fits.
MAX_NFE = 1000
MAX_CANDIDATES = 64


@dataclass(frozen=True)
class InferenceConfig:
    """How a planning method turns a planner and IVDs into actions."""

    sampler: str = option("dpmpp_2m", "diffusion sampler of each plan", choices=SAMPLERS)
    nfe: int | None = option(10, "network evaluations per plan (none: the sampler's default steps, heun 64 = "
                                "127 NFE)", minimum=1, maximum=MAX_NFE)
    snap: str = option("reach_cell", snap_help() + " (all but none ask --dynamics what the agent's actions do)",
                       choices=SNAPS)
    dynamics: str = option("learned", "what project, feasible and reach know of the agent's actions: learned = "
                                      "a dynamics model learned from the training agents' transitions "
                                      "(--dynamics-model, `ucap train dynamics`); true = the hand-coded "
                                      "primitive table (hand-written knowledge: the true dynamics)",
                           choices=DYNAMICS)
    execute: int | None = option(1, "planned actions run open loop before replanning (none: the whole plan, "
                                    "the reference)", minimum=1, maximum=HORIZON)
    candidates: int = option(4, "plans sampled at each replanning, each from its own noise; --choose says "
                                "which one runs", minimum=1, maximum=MAX_CANDIDATES)
    choose: str = option("grounded", "which of several candidate plans runs: vote = the executed frames most of them "
                                 "agree on (the planner's own mode); route = the one whose frames bring the agent "
                                 "nearest the instruction's object by the planner's learned route map (planners "
                                 "trained with --route input); grounded = the one whose chain ends fewest actions "
                                 "from facing the cell the planner's grounding picks, by --dynamics",
                   choices=CHOICES)
    label: str = option("ivd", "what labels the transitions the agent runs with actions: ivd = the agent's IVD "
                               "(its own, else the universal one); dynamics = the learned dynamics (--dynamics), "
                               "inverted: the action it says makes the transition, the IVD where it knows none "
                               "(an IVD for agents whose primitives no IVD's data had)", choices=LABELLERS)
    precision: str = option("auto", f"of the planner's network evaluations: {PRECISION_HELP}", choices=PRECISIONS)
    examples: str | None = option(None, "example trajectories for an example-conditioned planner "
                                        "(`ucap data examples`)", metavar="PATH")
    device: str = option("auto", f"where the planner runs: {DEVICE_HELP}")

    def __post_init__(self):
        validate(self)

    def to_dict(self) -> dict:
        return asdict(self)

    def asks_dynamics(self) -> bool:
        """Whether acting asks a dynamics model what the agent's actions do (snapping, the grounded choice, or
        labelling by the dynamics)."""
        return (needs_dynamics(self.snap) or (self.candidates > 1 and self.choose == "grounded")
                or self.label == "dynamics")

    def with_overrides(self, **overrides) -> "InferenceConfig":
        return replace(self, **{k: v for k, v in overrides.items() if v is not None})


#: ``efficient``: the measured best on validation layouts (10-NFE DPM-Solver++; 8 candidate plans, of which the
#: one whose chain ends nearest the planner's own grounded goal runs; plans replaced by the agent's own shortest
#: legal chain to the cell where they end; replanning after every action: docs/experiments/winback.md);
#: ``reference``: the paper's protocol (64 Heun steps = 127 NFE, one plan, rounded codes, the whole 3-action plan
#: run).
INFERENCE_PRESETS = {
    "efficient": InferenceConfig(),
    "reference": InferenceConfig(sampler="heun", nfe=None, snap="none", execute=None, candidates=1),
}


def get_inference(name: str, level: str | None = None) -> InferenceConfig:
    """The inference preset ``name``; ``efficient`` on ``level`` is that level's measured best
    (:data:`ucap.core.level_settings.LEVEL_SETTINGS`)."""
    if name not in INFERENCE_PRESETS:
        raise UcapError(f"unknown inference preset {name!r}; known: {', '.join(INFERENCE_PRESETS)}")
    if name == "efficient" and level is not None:
        from ucap.core.level_settings import level_settings
        from ucap.world.envs.levels import get_level

        return INFERENCE_PRESETS[name].with_overrides(**level_settings(get_level(level).name, "inference"))
    return INFERENCE_PRESETS[name]


# --- controllers --------------------------------------------------------------------------------

@runtime_checkable
class Controller(Protocol):
    """What the harness drives (see the module docstring); ``diagnostics`` is None for methods that do not plan."""

    name: str
    diagnostics: "Diagnostics | None"

    def begin(self, envs, obs, indices=None) -> None: ...  # indices: only these envs restart (None: all)

    def act(self, envs, obs, active) -> np.ndarray: ...


class ExpertController:
    """The shortest-path expert (replans from scratch at every episode start)."""

    name = "expert"
    diagnostics = None

    def begin(self, envs, obs) -> None:
        self.queues = [deque(expert_plan(env) or [DONE]) for env in envs]

    def act(self, envs, obs, active) -> np.ndarray:
        return np.array([q.popleft() if (a and q) else DONE for q, a in zip(self.queues, active)])


class PolicyController:
    """Drives a batch of envs of one agent with an IL policy (:class:`ucap.models.il.Policy`); a policy of a
    partial view acts on each env's last views (:class:`ucap.models.il.FrameStack`, emptied at each begin)."""

    name = "policy"
    diagnostics = None

    def __init__(self, policy):
        from ucap.models.il import FrameStack

        self.policy = policy  # any object with act(); one without an observation sees the full grid
        partial = getattr(policy, "observation", "full") != "full"
        self.stack = FrameStack(policy.net.config.history) if partial else None

    def begin(self, envs, obs, indices=None) -> None:  # a full-view policy keeps nothing between steps
        self.agent = envs[0].unwrapped.embodiment
        if self.stack is not None:
            self.stack.reset(obs, indices)

    def act(self, envs, obs, active) -> np.ndarray:
        actions = np.full(len(envs), DONE)
        idx = np.flatnonzero(active)
        if len(idx) and self.stack is not None:
            actions[idx] = self.policy.act(self.stack.push(obs, idx), [obs[i]["mission"] for i in idx], self.agent,
                                           np.array([obs[i]["direction"] for i in idx]))
        elif len(idx):
            actions[idx] = self.policy.act(np.stack([obs[i]["image"] for i in idx]),
                                           [obs[i]["mission"] for i in idx], self.agent)
        return actions


@dataclass
class Diagnostics:
    """Counts over planned transitions (see :mod:`ucap.act.snap`)."""

    planned: int = 0
    valid: int | None = 0     # None: not measured (a controller without diagnostics)
    static: int | None = 0
    feasible: int | None = 0  # None: not measured (no dynamics model, or no diagnostics)
    executed: int = 0
    executed_checked: int = 0

    def rates(self) -> dict:
        n = max(self.planned, 1)

        def rate(count):
            return None if count is None else count / n

        return {"planned_transitions": self.planned, "valid_rate": rate(self.valid),
                "static_rate": rate(self.static), "feasible_rate": rate(self.feasible),
                "executed_match_rate": self.executed / max(self.executed_checked, 1)}


@dataclass
class _Queued:
    actions: deque = field(default_factory=deque)
    frames: deque = field(default_factory=deque)  # the planned frame each queued action should lead to
    expected: np.ndarray | None = None             # what the action just executed should have led to


@dataclass(frozen=True)
class PlanSource:
    """Where a planning controller's plans come from, and how many frames each has:
    ``frames(envs, obs, indices) -> (len(indices), horizon, X, Y, 3)`` uint8."""

    horizon: int
    frames: Callable
    candidates: int = 1  # plans per env that ``frames`` returns, env by env: ``(len(indices) * candidates, ...)``
    choose: Callable | None = None  # ``(B, candidates, H, X, Y, 3) snapped plans, current, controller -> (B, H, ...)``
    planner: object = None  # the diffusion planner behind ``frames`` (None: the oracle's)


class PlanningController:
    """Plan frames, label them with the agent's IVD, execute open loop, replan.

    ``source`` supplies the plans (the diffusion planner, or the oracle) and
    their horizon; ``inference`` says how they are snapped and how many of
    their actions run before the next plan; ``dynamics`` answers what the
    agent's actions do, for snapping and the feasibility diagnostic (None:
    neither needs it).
    """

    def __init__(self, name: str, source: PlanSource, ivds: dict, inference: InferenceConfig = InferenceConfig(),
                 dynamics: Dynamics | None = None):
        self.name, self.source, self.ivds, self.snap, self.label = name, source, ivds, inference.snap, inference.label
        if dynamics is None and (needs_dynamics(self.snap) or self.label == "dynamics"):
            raise UcapError(f"--snap {self.snap} and --label {self.label} need a dynamics model (see --dynamics)")
        self.dynamics = dynamics
        self.trace = None  # or ``trace(envs, need, current, sampled, snapped, planned, labels)`` (ucap.act.trace)
        self.diagnose = True
        self.diagnostics = Diagnostics(feasible=None if dynamics is None else 0)
        self.horizon = source.horizon
        self.execute = self.horizon if inference.execute is None else inference.execute
        if not 1 <= self.execute <= self.horizon:
            raise UcapError(f"--execute must be between 1 and the plan horizon ({self.horizon}), "
                            f"got {inference.execute}")

    def without_diagnostics(self) -> "PlanningController":
        """Count plans only: the valid, static and feasible checks of every planned transition cost about as
        much as labelling it, and a user's own loop never reads them (``ucap evaluate`` does)."""
        self.diagnose = False
        self.diagnostics = Diagnostics(valid=None, static=None, feasible=None)
        return self

    def begin(self, envs, obs, indices=None) -> None:
        """New episodes in every env, or in ``indices`` only (a vector env's sub-envs restart one by one)."""
        if indices is not None:
            for i in indices:
                self.queues[i], self.plans_log[i] = _Queued(), []
            return
        self.queues = [_Queued() for _ in envs]
        agent = envs[0].unwrapped.embodiment
        if agent.observation != "full":
            raise UcapError(f"the planner plans whole grids; agent {agent.name!r} sees {agent.observation} (planning "
                            "in partial views: docs/observations.md); evaluate it with --policy")
        if agent.id not in self.ivds and self.label != "dynamics":
            raise UcapError(f"no IVD for agent {agent.name!r} (train one with `ucap train ivd --agent {agent.name}`)")
        self.ivd, self.embodiment = self.ivds[agent.id] if agent.id in self.ivds else None, agent
        if self.label == "dynamics":
            self.ivd = DynamicsLabeller(agent, self.dynamics, self.ivd)
        self.plans_log = [[] for _ in envs]

    def act(self, envs, obs, active) -> np.ndarray:
        for i, q in enumerate(self.queues):  # did the action just executed reach its planned frame?
            if active[i] and q.expected is not None:
                self.diagnostics.executed_checked += 1
                self.diagnostics.executed += int(np.array_equal(q.expected, obs[i]["image"]))
            q.expected = None
        need = [i for i, q in enumerate(self.queues) if active[i] and not q.actions]
        if need:
            self._replan(envs, obs, need)
        actions = np.full(len(envs), DONE)
        for i, q in enumerate(self.queues):
            if active[i] and q.actions:
                actions[i], q.expected = q.actions.popleft(), q.frames.popleft()
        return actions

    def _replan(self, envs, obs, need: list[int]) -> None:
        current = np.stack([obs[i]["image"] for i in need])
        k = self.source.candidates
        sampled = self.source.frames(envs, obs, need)
        planned = snapped = snap_plans(sampled, np.repeat(current, k, 0), self.snap, self.embodiment, self.dynamics)
        if k > 1:
            planned = self.source.choose(planned.reshape(len(need), k, *planned.shape[1:]), current, self)
        chain = np.concatenate([current[:, None], planned], axis=1)  # x0, p1, ..., pH
        labels = [self.ivd.predict(chain[:, k], chain[:, k + 1]) for k in range(self.execute)]  # what will run
        if self.trace is not None:  # off unless asked: what each stage decided (attribution of failures)
            self.trace(envs, need, current, sampled, snapped, planned, labels)
        d = self.diagnostics
        for j, i in enumerate(need):
            q = self.queues[i]
            q.frames.clear()
            for k in range(self.horizon):
                before, after = chain[j, k], chain[j, k + 1]
                d.planned += 1
                if self.diagnose:
                    d.valid += int(frames.is_valid(after))
                    d.static += int(frames.static_layout_kept(after, current[j]))
                    if self.dynamics is not None:
                        d.feasible += int(snap.feasible(before, after, self.embodiment, self.dynamics))
                if k < self.execute:
                    q.actions.append(int(labels[k][j]))
                    q.frames.append(after)
            self.plans_log[i].append(planned[j])


def grounded_cells(planner, frames: np.ndarray, missions: list[str], agents) -> np.ndarray:
    """``(B, 2)``: the cell of each grid that the planner's grounding stage scores highest for its instruction
    (the grounding stage reads only the current grid and the instruction: the network's conditioning alone,
    ``prepare``, computes it, without a U-Net evaluation)."""
    import torch

    if not planner.config.goal_head:
        raise UcapError("this planner has no grounding stage (train it with --goal-loss above 0)")
    cond = planner.conditioner.inputs(frames, list(missions), list(agents), None, planner.device)
    with torch.no_grad(), torch.autocast(planner.device.type, dtype=planner.amp, enabled=planner.amp is not None):
        planner.denoiser.net.prepare(**cond)
    logits = planner.denoiser.net.goal_logits.float().flatten(1).cpu().numpy()
    return np.stack(np.unravel_index(logits.argmax(1), tuple(planner.config.grid)), axis=1)


class GroundedPathController:
    """An oracle ceiling, not a method: the shortest path on the true dynamics (the expert's search) to face
    the cell the planner's learned grounding stage picks for the instruction. What the diffusion planner adds
    over knowing where to go is the gap between this and UCAP."""

    name = "grounded-path"
    diagnostics = None

    def __init__(self, planner):
        self.planner = planner

    def begin(self, envs, obs) -> None:
        from ucap.world.expert import shortest_plan

        images = np.stack([o["image"] for o in obs])
        goals = grounded_cells(self.planner, images, [o["mission"] for o in obs],
                               [e.unwrapped.embodiment for e in envs])
        self.queues = []
        for env, goal in zip(envs, goals):
            base = env.unwrapped
            path = shortest_plan(base.full_grid(), base.agent_pos, base.agent_dir, [tuple(goal)],
                                 base.embodiment)
            self.queues.append(deque(path or [DONE]))

    def act(self, envs, obs, active) -> np.ndarray:
        return np.array([q.popleft() if (a and q) else DONE for q, a in zip(self.queues, active)])


def oracle_frames(horizon: int = HORIZON) -> PlanSource:
    """The expert's true next ``horizon`` frames from each env's current state (padded with the last)."""

    def frames(envs, obs, indices):
        out = []
        for i in indices:
            sim = copy.deepcopy(envs[i].unwrapped)
            planned = [sim.step(action)[0]["image"] for action in (expert_plan(sim) or [])[:horizon]]
            planned += [planned[-1] if planned else obs[i]["image"]] * (horizon - len(planned))
            out.append(np.stack(planned))
        return np.stack(out)

    return PlanSource(horizon, frames)


def planner_frames(planner, inference: InferenceConfig = InferenceConfig(), seed: int = 0) -> PlanSource:
    """Plans from a trained diffusion planner (of its own horizon), batched over the envs that need one
    (``inference.candidates`` of them per env, each from its own noise)."""
    calls = {"n": 0}
    k = inference.candidates
    if k > 1 and inference.choose == "route" and planner.config.route != "input":
        raise UcapError("--choose route reads the planner's learned route map: this planner has none (train one "
                        "with --route input); use --choose vote")
    if k > 1 and inference.choose == "grounded" and not planner.config.goal_head:
        print("ucap: note: --choose grounded (the default) reads the planner's grounding stage, and this planner "
              "has none (trained with --goal-loss 0): it plans one candidate (--choose vote chooses among several "
              "without one)", file=sys.stderr)
        k = 1
    executed = planner.config.horizon if inference.execute is None else inference.execute

    def choose(candidates, current=None, controller=None):
        from ucap.act.steer import grounded_candidate, nearest_candidate, voted_candidate

        if inference.choose == "vote":
            return voted_candidate(candidates, executed)
        if inference.choose == "grounded":  # the grounding of the plan just sampled: one per env
            from ucap.act.trace import last_grounding
            return grounded_candidate(candidates, current, last_grounding(planner, k), controller.embodiment,
                                      controller.dynamics, controller.ivd if controller.snap == "none" else None)
        return nearest_candidate(candidates, planner.distances()[::k])  # one map per env: grid and instruction

    def frames(envs, obs, indices):
        calls["n"] += 1
        current = np.repeat(np.stack([obs[i]["image"] for i in indices]), k, 0)
        missions = [obs[i]["mission"] for i in indices for _ in range(k)]
        agents = [envs[i].unwrapped.embodiment for i in indices for _ in range(k)]
        return planner.plan(current, missions, agents, sampler=inference.sampler, nfe=inference.nfe,
                            seed=seed + calls["n"])

    return PlanSource(planner.config.horizon, frames, k, choose, planner)


# --- the factory --------------------------------------------------------------------------------

@dataclass(frozen=True)
class Method:
    """A method ready to evaluate: ``make()`` gives a fresh controller (one per agent, so diagnostics are per
    agent); ``config`` is what the report records about it."""

    name: str
    make: Callable[[], Controller]
    config: dict
    dynamics: Dynamics | None = None

    def note_unknown_actions(self, agents) -> None:
        """Before any episode: one note naming the agents' primitives that a learned dynamics model has no data
        for (its plans for them are snapped where it knows only)."""
        unknown = getattr(self.dynamics, "unknown_actions", None)
        gaps = {} if unknown is None else {a.name: unknown(a) for a in agents}
        gaps = {name: actions for name, actions in gaps.items() if actions}
        if gaps:
            listed = "; ".join(f"{name}: {', '.join(actions)}" for name, actions in gaps.items())
            print(f"ucap: note: the dynamics model has no data for some primitives of the agents evaluated "
                  f"({listed}): learn them from a few of their episodes (`ucap train dynamics --data POOLED,"
                  "AGENT_EPISODES`)", file=sys.stderr)


def load_planner(path, inference: InferenceConfig):
    """A trained planner on ``inference.device``, evaluating at ``inference.precision``."""
    from ucap.act.planner import Planner

    return Planner.load(path, examples=inference.examples, device=resolve_device(inference.device),
                        precision=inference.precision)


def _check_level(what: str, path, trained_on: str, level: str | None) -> None:
    """Every model is used on the level it was trained on (another level has other layouts, often another
    grid); ``None``: the caller drives its own envs (:func:`ucap.load_agent`)."""
    if level is not None and trained_on != level:
        raise UcapError(f"{what} ({path}) was trained on {trained_on}, not {level}")


def _run_training_data(run) -> str | None:
    """The dataset a planner or IVD run trained on (its ``config.json``), where it still exists."""
    import json
    from pathlib import Path

    path = Path(str(run))
    config = (path if path.is_dir() else path.parent) / "config.json"
    try:
        saved = json.loads(config.read_text())
        data = saved.get("data") or saved.get("train", {}).get("data")
    except (OSError, ValueError, AttributeError):
        return None
    return data if data and Path(data).exists() else None


def method_dynamics(inference: InferenceConfig, model=None, planner=None, ivd=None,
                    level: str | None = None) -> Dynamics | None:
    """The dynamics a planning method snaps with: the hand-coded table (``--dynamics true``), or a learned
    model: ``model``; else the pretrained set's, when the planner or an IVD is ``pretrained:NAME``; else one
    learned now from the planner's training data (the training agents' transitions; seconds), or, without a
    planner run (the oracle planner), from the IVDs'. None where the method needs none and has none (``--snap
    none``: the feasibility diagnostic is then not measured)."""
    needs = inference.asks_dynamics()
    if inference.dynamics == "learned" and model is None:
        from ucap.models.dynamics import LearnedDynamics

        sets = [p for p in [planner, *(ivd if isinstance(ivd, (list, tuple)) else [ivd])] if is_pretrained(p)]
        runs = [("planner", planner)] + [("IVD", p) for p in (ivd if isinstance(ivd, (list, tuple)) else [ivd])]
        found = [(kind, data) for kind, run in runs if run is not None and not sets
                 for data in [_run_training_data(run)] if data is not None]
        kind, data = found[0] if found else (None, None)
        if sets:
            model = sets[0]
        elif data is not None and needs:
            print(f"learning the dynamics model from the {kind}'s training data {data} (save it for next time: "
                  f"ucap train dynamics --data {data} --out DIR, then --dynamics-model DIR)", file=sys.stderr)
            model = LearnedDynamics.fit([data])
        elif not needs:
            return None
    dynamics = get_dynamics(inference.dynamics, model)
    _check_level("the dynamics model", model, getattr(dynamics, "level", None) or level, level)
    return dynamics


@dataclass(frozen=True)
class MethodChoice:
    """Which method acts (``ucap evaluate`` / ``render``): the keyword arguments of :func:`build_method`."""

    planner: str | None = option(None, "planner run directory (UCAP), or pretrained:goto-distractor", metavar="DIR")
    ivd: str | None = option(None, "IVD directory (from `ucap train ivd --agent all`), or pretrained:goto-distractor",
                             metavar="DIR")
    policy: str | None = option(None, "imitation-learning policy run directory (from `ucap train il`), or "
                                      "pretrained:goto-distractor", metavar="DIR")
    expert: bool = option(False, "the shortest-path expert (an oracle: the true dynamics)")
    oracle_planner: bool = option(False, "plan with the expert's true next frames (an oracle: validates the IVDs "
                                         "and the harness)")
    grounded_path: bool = option(False, "an oracle ceiling with --planner: the shortest path on the true dynamics "
                                        "(hand-written knowledge) to face the cell the planner's learned grounding "
                                        "stage picks; no plans")
    learned_path: bool = option(False, "a fully learned ceiling with --planner (knowledge learned, not UCAP): the "
                                       "shortest path on the learned dynamics (--dynamics-model) to face the cell "
                                       "the planner's learned grounding stage picks; no plans, no IVD")
    dynamics_model: str | None = option(None, "the learned dynamics model of --dynamics learned (from `ucap train "
                                              "dynamics`; default: the pretrained set's when --ivd is "
                                              "pretrained:NAME)", metavar="DIR")


def build_method(level, *, planner=None, ivd=None, policy=None, expert: bool = False, oracle_planner: bool = False,
                 grounded_path: bool = False, learned_path: bool = False, dynamics_model=None,
                 inference: InferenceConfig = InferenceConfig(), seed: int = 0) -> Method:
    """Exactly one method: ``planner`` + ``ivd`` (UCAP), ``oracle_planner`` + ``ivd``, ``grounded_path`` +
    ``planner`` (an oracle ceiling: :class:`GroundedPathController`), ``learned_path`` + ``planner`` (the learned
    ceiling: :mod:`ucap.act.ceiling`), ``policy`` (IL) or ``expert``, for
    ``level`` (every model must have been trained on it; ``None`` skips that check). ``ivd`` is one IVD
    directory or a list of them; ``dynamics_model`` the learned dynamics of ``inference.dynamics ==
    "learned"``. Every network (planner, IVDs, policy) runs on ``inference.device``; controllers still see
    numpy arrays."""
    from ucap.world.envs import get_level

    chosen = [m for m, v in (("planner", planner and not (grounded_path or learned_path)), ("expert", expert),
                             ("oracle_planner", oracle_planner), ("policy", policy), ("grounded_path", grounded_path),
                             ("learned_path", learned_path)) if v]
    if len(chosen) != 1:
        raise UcapError("choose one method: --planner DIR --ivd DIR, --oracle-planner --ivd DIR, --grounded-path "
                        "--planner DIR, --learned-path --planner DIR, --policy DIR or --expert")
    level = get_level(level).name if level is not None else None
    if expert:
        return Method("expert", ExpertController, {})
    device = resolve_device(inference.device)
    if grounded_path:
        if not planner:
            raise UcapError("--grounded-path reads a planner's grounding stage: give --planner DIR")
        loaded = load_planner(planner, inference)
        _check_level("the planner", planner, loaded.level, level)
        return Method("grounded-path", lambda: GroundedPathController(loaded),
                      {"planner": str(planner), "knowledge": "oracle", "device": str(loaded.device)})
    if learned_path:
        from ucap.act.ceiling import learned_path_method
        return learned_path_method(planner, dynamics_model, inference, level)
    if policy:
        from ucap.models.il import Policy
        loaded = Policy.load(policy).to(device)
        _check_level("the policy", policy, loaded.level, level)
        config = {"policy": str(policy), "variant": loaded.net.config.variant,
                  "illegal_actions": "masked to the agent's legal actions", "device": str(device)}
        return Method("il-" + loaded.net.config.variant, lambda: PolicyController(loaded), config)
    if not ivd and planner and is_pretrained(planner):
        ivd = planner  # a pretrained set ships its IVDs beside its planner
    if not ivd:
        raise UcapError("planning methods need --ivd DIR (see `ucap train ivd`)")
    from ucap.models.ivd import AnyAgentIVDs, load_ivds
    paths = list(ivd) if isinstance(ivd, (list, tuple)) else [ivd]
    ivds = {}
    for path in paths:
        loaded_ivds = load_ivds(path)
        if isinstance(loaded_ivds, AnyAgentIVDs):  # a universal IVD: every agent without one of its own
            _check_level("the universal IVD", path, loaded_ivds.universal.level, level)
            ivds = AnyAgentIVDs(loaded_ivds.universal.to(device), ivds)
        for agent_id, one in loaded_ivds.items():
            _check_level(f"the IVD of {one.embodiment.name}", path, one.level, level)
            ivds[agent_id] = one.to(device)
    dynamics = method_dynamics(inference, dynamics_model, None if oracle_planner else planner, ivd, level)
    config = {"inference": inference.to_dict(), "device": str(device),
              "ivd": [str(p) for p in paths] if isinstance(ivd, (list, tuple)) else str(ivd),
              "dynamics": None if dynamics is None else dynamics.name,
              "dynamics_model": None if dynamics_model is None else str(dynamics_model)}
    if oracle_planner:
        name, source = "oracle-planner", oracle_frames()
    else:
        loaded = load_planner(planner, inference)
        _check_level("the planner", planner, loaded.level, level)
        if loaded.one_step and inference.nfe in {get_inference(n, loaded.level).nfe for n in INFERENCE_PRESETS}:
            inference = replace(inference, nfe=1)  # a preset's NFE, not one asked for: a distilled planner's own
            config["inference"] = inference.to_dict()
        name, source = "ucap", planner_frames(loaded, inference, seed)
        config.update(planner=str(planner), conditioning=loaded.config.conditioning, codec=loaded.config.codec,
                      precision=str(loaded.amp).replace("torch.", "") if loaded.amp else "float32",
                      device=str(loaded.device))
    return Method(name, lambda: PlanningController(name, source, ivds, inference, dynamics), config, dynamics)
