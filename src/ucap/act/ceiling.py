"""The fully learned ceiling: the planner's learned grounding, then the shortest path on the *learned* dynamics.

:class:`GroundedPathController` is the oracle ceiling (the
shortest path on the true dynamics to the cell the grounding picks); this is
the same with nothing but learned knowledge: the search asks the learned
dynamics model (``--dynamics-model``) what each of the agent's actions does,
as snapping does. No diffusion plans and no IVD: the search knows the action
of every step it takes. What UCAP loses against this row is lost between its
plans, its snapping and its IVD, never in what it knows of the world.

The path is searched from the real frame at the start, and again whenever the
real frame is not the one the model predicted (a wrong prediction), so a
model that is wrong somewhere costs steps, not the episode.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from ucap.core.embodiments import DIR_VECTORS, Embodiment
from ucap.core.errors import UcapError
from ucap.core.grid import DONE
from ucap.world.frames import pose_of, static_layout_kept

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


#: At most this many frames expanded per search (an 8x8 room has 256 poses; a maze with doors more).
MAX_EXPANDED = 200_000


def faces(frame: np.ndarray, goal) -> bool:
    """Whether the agent of ``frame`` faces cell ``goal``."""
    x, y, d = pose_of(frame)
    dx, dy = DIR_VECTORS[d]
    return (x + dx, y + dy) == (int(goal[0]), int(goal[1]))


def learned_path(frame: np.ndarray, goal, embodiment: Embodiment, dynamics) -> list[tuple[int, np.ndarray]] | None:
    """The shortest chain ``[(action, predicted frame), ...]`` from ``frame`` to facing ``goal``, breadth-first over
    the frames ``dynamics.successor`` predicts for the agent's actions (in its action order, so ties go to the
    earlier action). Successors the model does not know, that stand still or that change the layout (a toggled
    box vanishes) are left out; a toggled door is kept (the maze's doors). ``[]``: already facing it; None: no
    chain the model knows of."""
    if faces(frame, goal):
        return []
    start = frame.tobytes()
    parent: dict[bytes, tuple[bytes, int, np.ndarray] | None] = {start: None}
    frontier = deque([frame])
    while frontier and len(parent) < MAX_EXPANDED:
        here = frontier.popleft()
        key = here.tobytes()
        for action in embodiment.actions:
            nxt = dynamics.successor(here, action)
            if nxt is None or np.array_equal(nxt, here) or not static_layout_kept(nxt, here):
                continue
            nkey = nxt.tobytes()
            if nkey in parent:
                continue
            parent[nkey] = (key, action, nxt)
            if faces(nxt, goal):
                chain = []
                while parent[nkey] is not None:
                    nkey, action, nframe = parent[nkey]
                    chain.append((action, nframe))
                return chain[::-1]
            frontier.append(nxt)
    return None


class LearnedPathController:
    """Learned grounding + the shortest path on the learned dynamics (a fully learned ceiling; the module
    docstring). The goal cell is grounded once per episode, as the oracle ceiling does."""

    name = "learned-path"
    diagnostics = None

    def __init__(self, planner, dynamics):
        self.planner, self.dynamics = planner, dynamics

    def begin(self, envs, obs, indices=None) -> None:

        indices = range(len(envs)) if indices is None else indices
        seen = envs[0].unwrapped.embodiment.observation
        if seen != "full":  # it grounds and walks the agent's own frame: a whole grid
            raise UcapError(f"the learned ceiling reads whole grids; agent {envs[0].unwrapped.embodiment.name!r} "
                            f"sees {seen}")
        if not hasattr(self, "goals") or len(self.goals) != len(envs):
            self.goals, self.queues = [None] * len(envs), [deque() for _ in envs]
        images = np.stack([obs[i]["image"] for i in indices])
        goals = grounded_cells(self.planner, images, [obs[i]["mission"] for i in indices],
                               [envs[i].unwrapped.embodiment for i in indices])
        for i, goal in zip(indices, goals):
            self.goals[i], self.queues[i] = tuple(int(v) for v in goal), deque()

    def act(self, envs, obs, active) -> np.ndarray:
        actions = np.full(len(envs), DONE)
        for i in np.flatnonzero(active):
            frame, queue = obs[i]["image"], self.queues[i]
            if not queue or not np.array_equal(queue[0][0], frame):  # nothing planned, or a wrong prediction
                chain = learned_path(frame, self.goals[i], envs[i].unwrapped.embodiment, self.dynamics) or []
                queue.clear()
                before = frame
                for action, after in chain:
                    queue.append((before, action))
                    before = after
            if queue:
                actions[i] = queue.popleft()[1]
        return actions


def learned_path_method(planner, dynamics_model, inference, level: str | None):
    """The :class:`ucap.act.methods.Method` of ``--learned-path``: ``planner``'s grounding, the learned dynamics
    as ``--dynamics-model`` or the pretrained set gives it (:func:`ucap.act.methods.method_dynamics`). With
    ``--dynamics true`` it would be the oracle ceiling: that one is ``--grounded-path``."""
    from ucap.act.methods import Method, _check_level, load_planner, method_dynamics
    from ucap.core.errors import UcapError
    from ucap.models.dynamics import KNOWLEDGE

    if not planner:
        raise UcapError("--learned-path reads a planner's grounding stage: give --planner DIR")
    if inference.dynamics != "learned":
        raise UcapError("--learned-path searches the learned dynamics; the shortest path on the true dynamics is "
                        "the oracle ceiling, --grounded-path")
    loaded = load_planner(planner, inference)
    _check_level("the planner", planner, loaded.level, level)
    dynamics = method_dynamics(inference.with_overrides(snap="reach"), dynamics_model, planner, None, level)
    return Method("learned-path", lambda: LearnedPathController(loaded, dynamics),
                  {"planner": str(planner), "knowledge": KNOWLEDGE[dynamics.name], "dynamics": dynamics.name,
                   "dynamics_model": None if dynamics_model is None else str(dynamics_model),
                   "device": str(loaded.device)}, dynamics)
