"""Procedurally generated embodiments: random action spaces that can solve a level.

Six training agents are few points to learn "what an action space means" from,
so a planner trained on them extrapolates poorly to a new one. Here a planner
can instead train on many random embodiments, with the same total number of
episodes: each is a random subset of the navigation primitives (moves and
turns), plus the four interactions every paper agent has (pickup, drop,
toggle, done), kept only when the expert solves every probe layout of the
level with it. The held-out agents' own action sets are never drawn, so they
stay unseen.

A drawn embodiment is named and numbered by its action *set*
(``proc-<bitmask>``, an id in :data:`PROCEDURAL_IDS`), so the same set is the
same agent in every draw, process and session; its actions are in id order
(the expert's tie-breaking order), moves first.
"""

from __future__ import annotations

import hashlib
from typing import Iterable

import numpy as np

from ucap.core.embodiments import PRIMITIVES, Embodiment, get_embodiment, register_embodiment
from ucap.core.errors import UcapError

#: Moves and turns a drawn embodiment picks from, and the interactions it always has.
NAVIGATION = tuple(p.id for p in PRIMITIVES if p.is_navigation)
INTERACTIONS = (3, 4, 5, 6)
#: Ids of drawn embodiments: past the older user ids (< 32), within the datasets' int16 agent column.
PROCEDURAL_IDS = range(1000, 32000)
#: Sizes of the navigation subsets drawn (uniformly), and layouts the expert must solve.
SIZES = range(2, 9)
PROBE_LAYOUTS = 32


def set_name(actions: Iterable[int]) -> str:
    mask = sum(1 << a for a in set(actions))
    return f"proc-{mask:05x}"


def set_id(actions: Iterable[int]) -> int:
    digest = hashlib.sha256(set_name(actions).encode()).hexdigest()
    return PROCEDURAL_IDS[int(digest[:8], 16) % len(PROCEDURAL_IDS)]


def solves(level: str, emb: Embodiment, layouts: int = PROBE_LAYOUTS) -> bool:
    """Whether the expert finds a plan with ``emb`` on each of ``layouts`` training layouts of ``level``."""
    from ucap.world.envs import get_level, make_env
    from ucap.world.expert import expert_plan
    from ucap.world.seeds import split_seeds

    env = make_env(level, emb)
    for seed in split_seeds(level, "train", layouts, stream=f"{get_level(level).name}/procedural"):
        env.reset(seed=seed)
        if expert_plan(env) is None:
            return False
    return True


def draw_embodiments(level: str, count: int, seed: int = 0, exclude: Iterable = ()) -> list[Embodiment]:
    """``count`` distinct random embodiments that solve ``level`` (registered), none with the action set of
    an agent in ``exclude``; the same arguments draw the same embodiments."""
    banned = {get_embodiment(a).action_set for a in exclude}
    rng = np.random.default_rng([seed, 0x9C0C])
    drawn: dict[frozenset, Embodiment] = {}
    ids: set[int] = set()
    for _ in range(200 * count + 1000):
        if len(drawn) == count:
            return [register_embodiment(e.name, e.actions, id=e.id) for e in drawn.values()]
        size = int(rng.choice(SIZES))
        moves = sorted(int(a) for a in rng.choice(NAVIGATION, size=size, replace=False))
        actions = (*moves, *INTERACTIONS)
        key = frozenset(actions)
        if key in drawn or key in banned or set_id(actions) in ids:
            continue
        emb = Embodiment(id=set_id(actions), name=set_name(actions), actions=actions)
        if solves(level, emb):
            drawn[key] = emb
            ids.add(emb.id)
    raise UcapError(f"drew only {len(drawn)} of {count} embodiments that solve {level}")
