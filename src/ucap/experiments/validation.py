"""Validation embodiments: the action spaces that choices are made on.

Agents 6-7 and every agent of the zero-shot table are test agents: no option,
design, budget or NFE is chosen by looking at them, on any layouts. Choices
are made on *validation embodiments* instead, on validation layouts:

* drawn as :mod:`ucap.world.procedural` draws its training embodiments (a random
  subset of 2 to 8 moves and turns, plus pickup, drop, toggle and done, kept
  when the expert solves 32 training layouts of the level with it), but from a
  seed stream of their own (:data:`SEED`);
* only from the moves and turns the training agents have, so that, like
  agents 6-7, they need no data of their own (the universal IVD labels them,
  the learned dynamics knows their primitives);
* never the action set of a training, held-out, zero-shot or procedural
  training agent (the quick preset's draws).

``python benchmarks/choose_inference.py`` evaluates inference settings on them.
"""

from __future__ import annotations

from ucap.core.embodiments import Embodiment, get_embodiment
from ucap.experiments.graph import ID_AGENTS, OOD_AGENTS

#: The seed of the validation draws (the procedural training draws use the data stage's, 0).
SEED = 0x5EED7
COUNT = 4


def validation_embodiments(level: str = "goto-distractor", count: int = COUNT, preset: str = "quick",
                           train_agents=ID_AGENTS, heldout_agents=OOD_AGENTS) -> list[Embodiment]:
    """``count`` validation embodiments of ``level`` (registered; the same arguments give the same ones)."""
    import numpy as np

    from ucap.data.presets import procedural_jobs
    from ucap.experiments.zeroshot import new_agents
    from ucap.world.procedural import INTERACTIONS, SIZES, set_id, set_name, solves

    moves = sorted({a for agent in train_agents for a in get_embodiment(agent).actions} - set(INTERACTIONS))
    taken = {get_embodiment(a).action_set for a in [*train_agents, *heldout_agents, *new_agents()]}
    taken |= {get_embodiment(stem.split("/")[-1]).action_set
              for stem in procedural_jobs(preset, level, train_agents, heldout_agents)}
    rng = np.random.default_rng([SEED, 0x9C0C])
    drawn: list[Embodiment] = []
    from ucap.core.embodiments import register_embodiment
    while len(drawn) < count:
        size = int(rng.choice([s for s in SIZES if s <= len(moves)]))
        actions = (*sorted(int(a) for a in rng.choice(moves, size=size, replace=False)), *INTERACTIONS)
        if frozenset(actions) in taken:
            continue
        taken.add(frozenset(actions))
        emb = Embodiment(id=set_id(actions), name=set_name(actions), actions=actions)
        if solves(level, emb):
            drawn.append(register_embodiment(emb.name, emb.actions, id=emb.id))
    return drawn
