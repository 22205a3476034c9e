"""What a dataset's frames are: the observation space of the agent that made them.

A dataset records its agent's own observations only (:mod:`ucap.core.observations`): an
``egocentric`` agent's ``frames`` are its ``7 x 7 x 3`` views, a ``pixels`` agent's its ``56 x 56 x 3``
renderings, and no full grid is stored beside them (the layout is known by its content hash alone,
``episode_start_hash``, which the splits need). Such a dataset's attributes say so
(``observation``, ``frame_shape``); a dataset without them is ``full`` (every dataset made before
observation spaces, unchanged). A pool holds one observation space: its frames are batched together.
"""

from __future__ import annotations

from ucap.core.errors import UcapError
from ucap.core.observations import FULL, frame_shape


def observation_attrs(agent, grid: tuple[int, int] | None = None) -> dict:
    """The attributes (and block-fingerprint entries, without ``grid``) recording ``agent``'s observation
    space; none for a full-view agent, whose datasets and fingerprints stay what they were."""
    if agent.observation == FULL:
        return {}
    attrs = {"observation": agent.observation}
    if grid is not None:
        attrs["frame_shape"] = list(frame_shape(agent.observation, grid))
    return attrs


def observation_of(attrs: dict) -> str:
    """A dataset's (or a source's) observation space, from its attributes."""
    return attrs.get("observation", FULL)


def check_one_observation(named: dict[str, str], what: str = "a mix") -> str:
    """The one observation space of ``named`` (path -> observation), else one clear error: a pool's frames
    have one shape, so agents that see differently are trained from datasets of their own."""
    spaces = sorted(set(named.values()))
    if len(spaces) > 1:
        example = {space: next(p for p, s in named.items() if s == space) for space in spaces}
        listed = ", ".join(f"{s} ({example[s]})" for s in spaces)
        raise UcapError(f"{what} holds one observation space, these datasets see differently: {listed}; mix "
                        "the agents of each observation space apart (docs/observations.md)")
    return spaces[0] if spaces else FULL


def require_full(observation: str, what: str, hint: str = "") -> None:
    """Refuse a model that reads whole grids on data or agents of a partial view (one clear line)."""
    if observation != FULL:
        raise UcapError(f"{what} reads whole grids; this data is {observation} (an agent's own partial view)"
                        f"{hint}")
