"""Where a planning agent loses an episode: a trace of what each stage decided, and the rule that blames one.

A UCAP step passes four stages: the planner samples a plan, snapping turns it
into a chain of frames under the learned dynamics, the dynamics say which
action makes each frame, and the IVD labels the chain's first transition with
an action. :class:`Tracer` (set as ``PlanningController.trace``; off by default,
so a user's ``act()`` loop pays nothing) records, at every replanning, each
stage's output against the truth, measured in *true* distance ``D``: the
fewest actions of this agent to face the goal cell under the true dynamics.
The goal is the cell the planner's grounding picks at the episode's start,
the goal of the oracle ceiling (so an episode the oracle wins has a goal that
is a target, reached within the budget).

:func:`stage_error` names the first stage, in that order, that went wrong at a
step (the doc's rule):

* ``plan``: the sampled plan's last pose does not lie on a shortest path from
  the agent to facing the goal (it stays, ends no nearer, or ends nearer but
  off every shortest path) -- with ``reach`` (the default) only where a plan
  ends is used;
* ``snap``: the plan is on course, but the snapped chain's first frame is no
  step nearer the goal, and snapping the same plan with the true dynamics is
  not either (no chain found, or the wrong one);
* ``dynamics``: snapping with the true dynamics would have stepped nearer and
  the learned one did not (the model misled the search), or the chain's first
  frame is one no action of the agent makes (a transition predicted wrongly);
* ``ivd``: the chain is right, but the IVD's action is not one of those that
  make its first frame (the true dynamics say which);
* none: every stage was right, and then the step does bring the agent one
  action nearer (the true dynamics are deterministic).

:func:`classify` blames a lost episode on the stage that went wrong at its
first *wasted* step (a step that did not bring the agent one action nearer);
``budget`` where no step was wasted (the budget was too short for the
shortest path: never, where the oracle wins). Stage errors on steps that
still made progress are harmless and not blamed.

The tracer reads the first action of every plan: with ``--execute 1`` (the
default) that is every step.
"""

from __future__ import annotations

import math
from collections import Counter, deque

import numpy as np

from ucap.act.label import makes
from ucap.act.snap import SNAPS, _cell_gap, _pose_gap, _shortest_to_nearest, project
from ucap.act.steer import goal_distances
from ucap.core.embodiments import DIR_VECTORS, Embodiment
from ucap.core.grid import BALL, BOX, KEY, WALL
from ucap.models.dynamics import TRUE_DYNAMICS
from ucap.world.frames import is_valid, pose_of, pose_steps, same_ignoring_hidden

#: What the plan's last pose faces, other than the goal: another object, a wall, or floor.
_FACED = {BALL: "another object", BOX: "another object", KEY: "another object", WALL: "a wall"}
#: What an episode is blamed on, in the pipeline's order; ``unexplained``: a wasted step no stage is blamed for.
STAGES = ("plan", "snap", "dynamics", "ivd", "budget", "unexplained")
INF = math.inf


def distances(frame: np.ndarray, embodiment: Embodiment, goal) -> dict:
    """True distance ``D``: per pose of the agent over ``frame``'s layout, the fewest of its actions to face
    ``goal`` (poses that cannot reach it, and cells the agent cannot stand on, are absent)."""
    return goal_distances(frame, embodiment, goal, TRUE_DYNAMICS)


def reachable(frame: np.ndarray, embodiment: Embodiment) -> dict:
    """Per pose, the fewest actions from the agent's pose in ``frame`` to it (true dynamics)."""
    step = pose_steps(frame, embodiment)
    start = pose_of(frame)
    dist, frontier = {start: 0}, deque([start])
    while frontier:
        here = frontier.popleft()
        for _, nxt in step(here):
            if nxt not in dist:
                dist[nxt] = dist[here] + 1
                frontier.append(nxt)
    return dist


def _pose(frame: np.ndarray):
    return pose_of(frame) if is_valid(frame) else None


def step_record(current, plan, snapped, true_snapped, action: int, embodiment: Embodiment, goal, dynamics,
                found: bool | None = None, grounded=None) -> dict:
    """What each stage decided at one replanning, against the truth (the module docstring): ``plan`` as sampled
    ``(H, X, Y, 3)``, ``snapped`` as the agent runs it, ``true_snapped`` the same plan snapped with the true
    dynamics, ``action`` the IVD's label of its first transition, ``found`` whether snapping's search found a
    chain (None: not a searching snap), ``grounded`` the cell the grounding picks now."""
    dist, near = distances(current, embodiment, goal), reachable(current, embodiment)
    here = pose_of(current)
    now = dist.get(here, INF)
    last = plan[-1] if is_valid(plan[-1]) else project(plan[-1], current, dynamics)
    end = pose_of(last)
    detour = near.get(end, INF) + dist.get(end, INF) - now
    first = snapped[0]

    def nearer(frame):
        pose = _pose(frame)
        return pose is not None and dist.get(pose, INF) == now - 1

    fx, fy = end[0] + DIR_VECTORS[end[2]][0], end[1] + DIR_VECTORS[end[2]][1]
    inside = 0 <= fx < current.shape[0] and 0 <= fy < current.shape[1]
    faced = "goal" if (fx, fy) == tuple(goal) else _FACED.get(int(current[fx, fy, 0]) if inside else WALL, "floor")
    return {"pose": here, "distance": now, "plan_end": end, "plan_end_distance": dist.get(end, INF),
            "plan_valid": bool(is_valid(plan[-1])), "plan_end_faces": faced,
            "plan_detour": detour, "plan_on_course": end != here and detour == 0,
            "grounding_moved": None if grounded is None else tuple(int(v) for v in grounded) != tuple(goal),
            "snap_found": found, "snapped_pose": _pose(first), "snap_progress": nearer(first),
            "true_snap_progress": nearer(true_snapped[0]),
            "needed": makes(current, first, embodiment, TRUE_DYNAMICS),
            "believed": makes(current, first, embodiment, dynamics), "action": int(action)}


def stage_error(rec: dict) -> tuple[str | None, str]:
    """The first stage that went wrong at a step (the module docstring's order) and why, or ``(None, "")``."""
    if not rec["plan_on_course"]:
        if rec.get("grounding_moved"):
            why = "the grounding moved to another cell"
        elif rec["plan_end"] == rec["pose"]:
            why = "the plan stays"
        elif rec["plan_end_distance"] >= rec["distance"]:
            why = "the plan ends no nearer"
        else:
            why = "the plan ends nearer, off every shortest path"
        return "plan", why
    if not rec["snap_progress"]:
        if rec["true_snap_progress"]:
            return "dynamics", "the learned dynamics misled snapping"
        return "snap", "no chain found" if rec["snap_found"] is False else "the wrong chain"
    if not rec["needed"]:
        return "dynamics", "no action makes the chain's first frame"
    if rec["action"] not in rec["needed"]:
        return "ivd", f"labelled {rec['action']}, the chain needs {rec['needed']}"
    return None, ""


def after_step(rec: dict, current: np.ndarray, real: np.ndarray, embodiment: Embodiment, goal, dynamics) -> dict:
    """``rec`` completed with what acting did: the real next frame's distance, whether the step made progress,
    whether it is the chain's frame, and whether the learned dynamics predicted it."""
    dist = distances(real, embodiment, goal) if is_valid(real) else {}
    pose = _pose(real)
    rec["next_distance"] = dist.get(pose, INF) if pose is not None else INF
    rec["progress"] = rec["next_distance"] == rec["distance"] - 1
    predicted = dynamics.successor(current, rec["action"])
    rec["dynamics_right"] = predicted is not None and same_ignoring_hidden(predicted, real)
    rec["error"], rec["why"] = stage_error(rec)
    return rec


def classify(records: list[dict], success: bool) -> dict:
    """One episode's verdict (the module docstring): ``stage`` None where it was won."""
    if success:
        return {"stage": None}
    wasted = [(t, r) for t, r in enumerate(records) if not r["progress"]]
    t, first = wasted[0] if wasted else (None, None)
    stage = "budget" if first is None else (first["error"] or "unexplained")
    return {"stage": stage, "why": "" if first is None else first["why"], "first_wasted_step": t,
            "wasted": len(wasted), "waste_by_stage": dict(Counter(r["error"] or "unexplained" for _, r in wasted)),
            "ended_progressing": bool(records) and all(r["progress"] for r in records[-3:])}


def last_grounding(planner, candidates: int = 1) -> np.ndarray:
    """``(B, 2)``: the cell the grounding stage scored highest in ``planner``'s last plan (one per env of its
    ``candidates``), read from that plan's own network evaluation: the stage reads only the grid and the
    instruction, so it is what :func:`ucap.act.ceiling.grounded_cells` gives, without another evaluation."""
    logits = planner.denoiser.net.goal_logits.float().flatten(1).cpu().numpy()[::candidates]
    return np.stack(np.unravel_index(logits.argmax(1), tuple(planner.config.grid)), axis=1)


class Tracer:
    """``PlanningController.trace``: a :func:`step_record` per env per replanning (``records[i]``), completed by
    :meth:`after_step` once the harness has stepped env ``i``. The goal is grounded at :meth:`begin` by the
    controller's planner (the oracle ceiling's goal); the dynamics are those the controller snaps with."""

    def __init__(self, controller):
        self.planner, self.dynamics, self.snap = controller.source.planner, controller.dynamics, controller.snap
        self.candidates = controller.source.candidates
        controller.trace = self

    def begin(self, envs, obs) -> None:
        from ucap.act.ceiling import grounded_cells

        goals = grounded_cells(self.planner, np.stack([o["image"] for o in obs]), [o["mission"] for o in obs],
                               [env.unwrapped.embodiment for env in envs])
        self.goals = [tuple(int(v) for v in g) for g in goals]
        self.records: list[list[dict]] = [[] for _ in envs]
        self._current: dict = {}

    def __call__(self, envs, need, current, sampled, snapped, planned, labels) -> None:
        k = self.candidates
        grounded = last_grounding(self.planner, k)
        apply = SNAPS[self.snap].apply
        for j, i in enumerate(need):
            emb = envs[i].unwrapped.embodiment
            c = next(c for c in range(k) if np.array_equal(snapped[j * k + c], planned[j]))  # the candidate run
            plan = sampled[j * k + c]
            true = plan if apply is None else apply(plan, current[j], emb, TRUE_DYNAMICS)
            found = None
            if self.snap in ("reach", "reach_cell"):
                goal = pose_of(plan[-1] if is_valid(plan[-1]) else project(plan[-1], current[j], self.dynamics))
                start = pose_of(current[j])
                gap = _cell_gap if self.snap == "reach_cell" and goal[:2] != start[:2] else _pose_gap
                found = bool(_shortest_to_nearest(self.dynamics.pose_steps(current[j], emb), start, goal, 8, gap))
            self.records[i].append(step_record(current[j], plan, planned[j], true, labels[0][j], emb,
                                               self.goals[i], self.dynamics, found, grounded[j]))
            self._current[i] = current[j]

    def after_step(self, i: int, real: np.ndarray, embodiment: Embodiment) -> None:
        """Env ``i`` has stepped to ``real``: complete its last record."""
        if i in self._current:
            after_step(self.records[i][-1], self._current.pop(i), real, embodiment, self.goals[i], self.dynamics)
