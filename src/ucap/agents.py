"""Controllers with one interface: the expert, the UCAP agent, and the oracle-planner agent.

A controller drives a batch of environments of one agent::

    controller.begin(envs, obs)                 # new episodes
    actions = controller.act(envs, obs, active) # one global primitive id per env (ignored where not active)

The UCAP agent plans ``horizon`` frames for every env whose queue is empty
(batched through the planner), optionally projects each planned frame onto a
valid grid, labels the transitions ``x0 -> p1 -> p2 -> p3`` with the agent's
IVD and queues the actions; they run open loop, then it replans::

    real   x0 ──a0──> x1 ──a1──> x2 ──a2──> x3 (replan here)
    plan   x0    p1        p2        p3       a_k = IVD(p_k, p_{k+1}), p_0 = x0

The oracle-planner agent does the same with the expert's true next frames
instead of a diffusion model, which validates the IVDs and the harness alone.
Every planned transition is scored by :mod:`ucap.plans`.
"""

from __future__ import annotations

import copy
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from ucap import plans
from ucap.errors import UcapError
from ucap.expert import expert_plan

DONE = 6
SNAPS = plans.SNAPS


class ExpertController:
    """The shortest-path expert (replans from scratch at every episode start)."""

    name = "expert"

    def begin(self, envs, obs) -> None:
        self.queues = [deque(expert_plan(env) or [DONE]) for env in envs]

    def act(self, envs, obs, active) -> np.ndarray:
        return np.array([q.popleft() if (a and q) else DONE for q, a in zip(self.queues, active)])


@dataclass
class Diagnostics:
    """Counts over planned transitions (see :mod:`ucap.plans`)."""

    planned: int = 0
    valid: int = 0
    static: int = 0
    feasible: int = 0
    executed: int = 0
    executed_checked: int = 0

    def rates(self) -> dict:
        n = max(self.planned, 1)
        return {"planned_transitions": self.planned, "valid_rate": self.valid / n, "static_rate": self.static / n,
                "feasible_rate": self.feasible / n,
                "executed_match_rate": self.executed / max(self.executed_checked, 1)}


@dataclass
class _Queued:
    actions: deque = field(default_factory=deque)
    frames: deque = field(default_factory=deque)  # the planned frame each queued action should lead to
    expected: np.ndarray | None = None             # what the action just executed should have led to


class PlanningController:
    """Plan frames, label them with the agent's IVD, execute open loop, replan.

    ``plan_frames(envs, obs, indices) -> (len(indices), horizon, X, Y, 3)``
    supplies the plans: the diffusion planner, or the oracle.
    """

    def __init__(self, name: str, plan_frames, ivds: dict, horizon: int = 3, snap: str = "none",
                 execute: int | None = None):
        if snap not in SNAPS:
            raise UcapError(f"unknown --snap {snap!r}: use none (rounding only), project (nearest valid grid) or "
                            "feasible (nearest chain of one-action successors)")
        self.name, self.plan_frames, self.ivds, self.horizon, self.snap = name, plan_frames, ivds, horizon, snap
        self.execute = horizon if execute is None else execute  # actions run open loop per plan (the reference: all)
        if not 1 <= self.execute <= horizon:
            raise UcapError(f"--execute must be between 1 and the plan horizon ({horizon}), got {execute}")
        self.diagnostics = Diagnostics()

    def begin(self, envs, obs) -> None:
        self.queues = [_Queued() for _ in envs]
        agent = envs[0].unwrapped.embodiment
        if agent.id not in self.ivds:
            raise UcapError(f"no IVD for agent {agent.name!r} (train one with `ucap train ivd --agent {agent.name}`)")
        self.ivd, self.embodiment = self.ivds[agent.id], agent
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
        planned = self.plan_frames(envs, obs, need)
        if self.snap == "project":
            planned = np.stack([[plans.project(p, c) for p in plan] for plan, c in zip(planned, current)])
        elif self.snap == "feasible":
            planned = np.stack([plans.project_feasible(plan, c, self.embodiment) for plan, c in zip(planned, current)])
        chain = np.concatenate([current[:, None], planned], axis=1)  # x0, p1, ..., pH
        labels = [self.ivd.predict(chain[:, k], chain[:, k + 1]) for k in range(self.horizon)]
        for j, i in enumerate(need):
            q = self.queues[i]
            q.frames.clear()
            for k in range(self.horizon):
                before, after = chain[j, k], chain[j, k + 1]
                d = self.diagnostics
                d.planned += 1
                d.valid += int(plans.is_valid(after))
                d.static += int(plans.static_layout_kept(after, current[j]))
                d.feasible += int(plans.feasible(before, after, self.embodiment))
                if k < self.execute:
                    q.actions.append(int(labels[k][j]))
                    q.frames.append(after)
            self.plans_log[i].append(planned[j])


def oracle_frames(horizon: int):
    """The expert's true next ``horizon`` frames from each env's current state (padded with the last)."""

    def plan_frames(envs, obs, indices):
        out = []
        for i in indices:
            sim = copy.deepcopy(envs[i].unwrapped)
            frames = []
            for action in (expert_plan(sim) or [])[:horizon]:
                frames.append(sim.step(action)[0]["image"])
            frames += [frames[-1] if frames else obs[i]["image"]] * (horizon - len(frames))
            out.append(np.stack(frames))
        return np.stack(out)

    return plan_frames


def planner_frames(planner, sampler: str = "heun", nfe: int | None = None, seed: int = 0):
    """Plans from a trained diffusion planner, batched over the envs that need one."""
    calls = {"n": 0}

    def plan_frames(envs, obs, indices):
        calls["n"] += 1
        frames = np.stack([obs[i]["image"] for i in indices])
        missions = [obs[i]["mission"] for i in indices]
        agents = [envs[i].unwrapped.embodiment for i in indices]
        return planner.plan(frames, missions, agents, sampler=sampler, nfe=nfe, seed=seed + calls["n"])

    return plan_frames
