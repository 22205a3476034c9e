"""The planner's conditioning: what the network is told about a window besides its noisy frames.

The current grid, the instruction's embedding, the agent (id or action space)
and, for ``example`` conditioning, an example trajectory of the agent. Shared
by training and sampling, so loading a planner never imports the trainer.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from ucap.core.errors import UcapError
from ucap.data.examples import pad_front
from ucap.data.store import open_dataset
from ucap.models.planner import window
from ucap.models.planner.model import PlannerConfig, agent_condition, get_codec
from ucap.models.text import MissionTable


@dataclass
class Conditioner:
    """Turns a batch of windows into the network's conditioning inputs."""

    config: PlannerConfig
    text: MissionTable
    examples: dict[int, np.ndarray] = field(default_factory=dict)  # agent id -> (K, E, X, Y, 3) uint8

    def __call__(self, batch: dict, vocabulary: list[str], rng: np.random.Generator | None,
                 device: torch.device) -> dict:
        """``batch["mission"]`` indexes ``vocabulary`` (the dataset's missions)."""
        missions = [vocabulary[m] for m in np.asarray(batch["mission"]).tolist()]
        return self.inputs(batch["frames"][:, 0], missions, batch["agent"], rng, device)

    def inputs(self, current: np.ndarray, missions: list[str], agents, rng: np.random.Generator | None,
               device: torch.device) -> dict:
        """Conditioning for current grids ``(B, X, Y, 3)``, their instructions and agents."""
        codec = get_codec(self.config.codec)
        cond = {"x0": codec.encode_context(current).to(device),
                "text": torch.from_numpy(self.text.lookup(missions)).to(device)}
        if self.config.window:  # the window around the agent, and the whole grid for the grounding and route stages
            origin = window.origins(current, self.config.window)
            cond.update(x0=codec.encode_context(window.crop(current, origin, self.config.window)).to(device),
                        scene=cond["x0"], origin=torch.from_numpy(origin).to(device))
        agent = agent_condition(self.config, agents)
        if agent is not None:
            cond["agent"] = agent.to(device)
        if self.config.conditioning == "example":
            ids = [a if isinstance(a, (int, np.integer)) else a.id for a in agents]
            cond["example"] = codec.encode_target(self.example_frames(ids, rng)).to(device)
        return cond

    def target(self, batch: dict, device: torch.device) -> torch.Tensor:
        """The frames to generate, encoded: ``(B, C, T, X, Y)`` (or ``(B, C, T, W, W)``, the windows)."""
        frames = np.asarray(batch["frames"])[:, 1:]
        if self.config.window:
            frames = window.crop(frames, window.origins(batch["frames"][:, 0], self.config.window), self.config.window)
        return get_codec(self.config.codec).encode_target(frames).to(device)

    def example_frames(self, agents, rng: np.random.Generator | None) -> np.ndarray:
        out = []
        for a in np.asarray(agents).tolist():
            if a not in self.examples:
                raise UcapError(f"no example trajectory for agent {a}; pass --examples with that agent")
            bank = self.examples[a]
            out.append(bank[0 if rng is None else rng.integers(len(bank))])
        return np.stack(out)


def load_examples(path: str, length: int) -> dict[int, np.ndarray]:
    """Example trajectories by agent id, front-padded to ``length`` frames."""
    ds = open_dataset(path)
    bank: dict[int, list[np.ndarray]] = {}
    for i in range(ds.num_episodes):
        ep = ds.episode(i)
        bank.setdefault(ep["agent"], []).append(pad_front(ep["frames"], length))
    return {a: np.stack(v) for a, v in bank.items()}
