"""Labelling a chain's transitions with actions from the learned dynamics: an IVD for any agent.

An IVD is learned from an agent's own transitions, and the universal IVD from
the training agents' pooled ones, so an agent whose primitives (or their
combination) no training agent had is labelled by a network that never saw
its actions. The learned dynamics model knows each primitive's effect
separately, per heading and kind of cell (``ucap train dynamics``; a new
primitive from a few of the agent's episodes), so inverting it labels a
transition of any agent it knows the primitives of: the action whose
predicted successor is the transition's next frame. Where it knows none that
does, the agent's IVD (its own or the universal one) labels the transition.

``--label dynamics`` (:class:`ucap.act.methods.InferenceConfig`) uses it for
every agent, ``--label auto`` for the agents without an IVD of their own;
every step stays learned.
"""

from __future__ import annotations

import numpy as np

from ucap.core.embodiments import Embodiment
from ucap.core.grid import DONE
from ucap.world.frames import is_valid, same_ignoring_hidden

#: Who labels the transitions the agent runs: ``ivd`` (its own IVD, or the universal one), ``dynamics``
#: (:class:`DynamicsLabeller`), or ``auto``: the agent's own IVD where it has one, else ``dynamics``.
LABELLERS = ("ivd", "dynamics", "auto")


def makes(before: np.ndarray, after: np.ndarray, embodiment: Embodiment, dynamics) -> list[int]:
    """The agent's actions that turn ``before`` into ``after`` under ``dynamics``."""
    if not (is_valid(before) and is_valid(after)):
        return []
    return [int(a) for a in embodiment.actions
            if (nxt := dynamics.successor(before, a)) is not None and same_ignoring_hidden(nxt, after)]


class DynamicsLabeller:
    """Labels ``before -> after`` with the first of the agent's actions the learned dynamics says makes it;
    where none does, with ``fallback`` (an IVD), else ``done``. The IVD interface (``predict``)."""

    def __init__(self, embodiment: Embodiment, dynamics, fallback=None):
        self.embodiment, self.dynamics, self.fallback = embodiment, dynamics, fallback

    def predict(self, before: np.ndarray, after: np.ndarray) -> np.ndarray:
        labels = np.array([(makes(b, a, self.embodiment, self.dynamics) or [-1])[0]
                           for b, a in zip(before, after)], dtype=np.int64)
        unknown = labels < 0
        if unknown.any():
            labels[unknown] = (self.fallback.predict(before[unknown], after[unknown]) if self.fallback is not None
                               else DONE)
        return labels
