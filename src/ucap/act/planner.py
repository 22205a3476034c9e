"""A trained planner, loaded for sampling plans.

``Planner.plan`` takes current grids, instructions and agents and returns the
next ``horizon`` grids it imagines, decoded by the planner's codec: rounded
and clamped codes (``raw``; projecting onto valid states is then the UCAP
agent's job) or valid grids with the current layout (``agent``).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

from ucap.core.errors import UcapError
from ucap.core.pretrained import resolve
from ucap.core.runtime import autocast_dtype, load_weights
from ucap.models.planner import window
from ucap.models.planner.checkpoint import load_checkpoint, saved_planner_config, saved_train_config
from ucap.models.planner.conditioning import Conditioner, load_examples
from ucap.models.planner.edm import sample
from ucap.models.planner.model import PlannerConfig, build_denoiser, get_codec
from ucap.models.text import MissionTable


class Planner:
    def __init__(self, denoiser, config: PlannerConfig, conditioner: Conditioner, level: str,
                 device: torch.device = torch.device("cpu"), precision: str = "auto"):
        self.denoiser, self.config, self.conditioner = denoiser.eval(), config, conditioner
        self.level, self.device = level, device
        self.precision = precision
        self.amp = autocast_dtype(precision, device)  # bf16 network evaluations where the hardware is fast
        self.one_step = False  # distilled into one network evaluation (``ucap train planner --distill``)
        self._told = False

    @classmethod
    def load(cls, path: str | Path, examples: str | None = None, device: str = "cpu",
             precision: str = "auto") -> "Planner":
        """From a run directory (its ``best.pt``), a checkpoint file or ``pretrained:<name>``."""
        path = Path(resolve(path, "planner"))
        ckpt = load_checkpoint(path / "best.pt" if path.is_dir() else path)
        config = saved_planner_config(ckpt)
        denoiser = load_weights(build_denoiser(config), ckpt["ema"], path, "planner config")
        bank = {}
        if config.conditioning == "example":
            source = examples or saved_train_config(ckpt).get("examples")
            if not source:
                raise UcapError("this planner is example-conditioned: pass --examples PATH")
            bank = load_examples(source, config.example_frames)
        conditioner = Conditioner(config, MissionTable(ckpt["encoder"], list(ckpt["missions"]), ckpt["text"].numpy()),
                                  bank)
        device = torch.device(device)
        planner = cls(denoiser.to(device), config, conditioner, ckpt["level"], device, precision)
        planner.one_step = bool(saved_train_config(ckpt).get("distill"))
        return planner

    @torch.no_grad()
    def plan(self, frames: np.ndarray, missions: list[str], agents, *, sampler: str, nfe: int | None = None,
             num_steps: int | None = None, seed: int = 0) -> np.ndarray:
        """``frames (B, X, Y, 3)`` uint8 -> planned ``(B, horizon, X, Y, 3)`` uint8. The sampler has no
        default here: inference settings come from :class:`ucap.act.methods.InferenceConfig`. A distilled
        planner plans in one evaluation whatever ``nfe`` says: it learned the end of its source's sampler from
        the highest noise level, not the denoiser at every level."""
        if self.one_step and (nfe, num_steps) != (1, None):
            if not self._told:
                print(f"ucap: note: this planner was distilled into one network evaluation; it plans with 1, "
                      f"not {nfe or num_steps}", file=sys.stderr)
                self._told = True
            nfe, num_steps = 1, None
        frames = np.asarray(frames)
        if tuple(frames.shape[1:3]) != tuple(self.config.grid):
            raise UcapError(f"this planner is for {self.config.grid} grids, got {frames.shape[1:3]}")
        cond = self.conditioner.inputs(frames, list(missions), list(agents), None, self.device)
        codec = get_codec(self.config.codec)
        size = self.config.window
        shape = (len(frames), codec.channels, self.config.horizon, *((size, size) if size else self.config.grid))
        generator = torch.Generator(device=self.device).manual_seed(seed)
        with torch.autocast(self.device.type, dtype=self.amp, enabled=self.amp is not None):
            cond = self.denoiser.net.prepare(**cond)  # once per plan, not at every network evaluation
            x = sample(self.denoiser, shape, sampler=sampler, nfe=nfe, num_steps=num_steps, generator=generator,
                       config=self.config.edm, device=self.device, **cond)  # the noise levels it was trained with
        if not size:
            return codec.decode(x.float().cpu(), frames)
        origin = window.origins(frames, size)  # decoded on the window (its layout), then pasted into the grid
        return window.paste(codec.decode(x.float().cpu(), window.crop(frames, origin, size)), frames, origin)

    def distances(self) -> np.ndarray:
        """The route stage's map of the last :meth:`plan`, ``(B, X, Y)`` in moves to the instruction's object:
        what the planner itself believes about how far each cell is (``--route input`` planners only)."""
        if self.config.route != "input":
            raise UcapError("this planner has no route stage (train it with --route input)")
        from ucap.models.planner.route import ROUTE_SCALE
        return self.denoiser.net.route_pred.float().cpu().numpy() * ROUTE_SCALE
