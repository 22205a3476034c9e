"""How a method acts: the inference settings every planning method shares.

:class:`InferenceConfig` is the one source of the planner's inference options
(``ucap evaluate``, ``ucap render``, the controllers and the reproduction
presets all take it). Its defaults are the measured best on 8x8 levels
(README "Planner quality per CPU-minute"); :data:`INFERENCE_PRESETS` keeps the
paper's protocol one flag away (``--inference reference``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

from ucap.errors import UcapError
from ucap.options import option
from ucap.planner.edm import SAMPLERS
from ucap.plans import SNAPS
from ucap.training import PRECISIONS


@dataclass(frozen=True)
class InferenceConfig:
    """How a planning method turns a planner and IVDs into actions."""

    sampler: str = option("dpmpp_2m", "diffusion sampler of each plan", choices=SAMPLERS)
    nfe: int | None = option(3, "network evaluations per plan (none: the sampler's default steps, heun 64 = "
                                "127 NFE)", minimum=1)
    snap: str = option("feasible", "none: round the planned codes; project: snap each planned frame to the "
                                   "nearest valid grid; feasible: snap the plan to the nearest chain of states the "
                                   "agent reaches one legal action at a time (uses the agent's action semantics)",
                       choices=SNAPS)
    execute: int | None = option(1, "planned actions run open loop before replanning (none: the whole plan, "
                                    "the reference)", minimum=1)
    precision: str = option("auto", "planner network evaluations: auto = bf16 where the hardware is fast",
                            choices=PRECISIONS)
    examples: str | None = option(None, "example trajectories for an example-conditioned planner "
                                        "(`ucap data examples`)", metavar="PATH")
    device: str = option("auto", "where the planner and IVDs run: auto, cpu, cuda or cuda:N")

    def __post_init__(self):
        for name, allowed in (("sampler", SAMPLERS), ("snap", SNAPS), ("precision", PRECISIONS)):
            if getattr(self, name) not in allowed:
                raise UcapError(f"unknown {name} {getattr(self, name)!r}; choose from {', '.join(allowed)}")
        for name in ("nfe", "execute"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise UcapError(f"{name} must be at least 1, got {value}")

    def to_dict(self) -> dict:
        return asdict(self)

    def with_overrides(self, **overrides) -> "InferenceConfig":
        return replace(self, **{k: v for k, v in overrides.items() if v is not None})


#: ``efficient``: the measured best (3-NFE DPM-Solver++, feasible snapping, replanning after every action);
#: ``reference``: the paper's protocol (64 Heun steps = 127 NFE, rounded codes, the whole 3-action plan run).
INFERENCE_PRESETS = {
    "efficient": InferenceConfig(),
    "reference": InferenceConfig(sampler="heun", nfe=None, snap="none", execute=None),
}


def get_inference(name: str) -> InferenceConfig:
    if name not in INFERENCE_PRESETS:
        raise UcapError(f"unknown inference preset {name!r}; known: {', '.join(INFERENCE_PRESETS)}")
    return INFERENCE_PRESETS[name]
