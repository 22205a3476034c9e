"""Reproduction presets: one scale for every stage of a pipeline.

* ``demo`` -- the whole Table 1 pipeline in about 5 minutes on 2 CPU cores
  (tiny data and training: numbers are a smoke test, not results);
* ``quick`` -- meaningful numbers on 2 CPU cores in about 2 hours (what a
  run cost is in docs/results.md);
* ``paper`` -- the reference's data sizes, training length and 4 seeds
  (the paper and the authors' code), with the reference-faithful planner; for GPUs.

``demo`` and ``quick`` use the trainers' and inference's own defaults (the
same as every command's), so a pipeline measures what a user gets.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from ucap.act.methods import INFERENCE_PRESETS, InferenceConfig, get_inference
from ucap.core.errors import UcapError
from ucap.core.level_settings import LEVEL_SETTINGS


#: A ``figure1_grid`` entry that the transfer study chooses: the N where single-agent planners fall furthest below
#: the pooled planner on validation layouts (:func:`ucap.experiments.transfer.shortfall`).
SHORTFALL = "shortfall"


@dataclass(frozen=True)
class ReproducePreset:
    data: str                       # dataset preset (ucap.data.presets)
    seeds: int
    planner: dict                   # planner TrainConfig fields (pooled and single-agent planners)
    ivd: dict                       # IVDTrainConfig fields
    il: dict                        # ILTrainConfig fields (every IL model)
    episodes: int                   # test episodes per agent
    inference: InferenceConfig = InferenceConfig()  # how UCAP plans and acts (default: the efficient protocol)
    nfe_grid: tuple[int, ...] = (3, 5, 10, 20, 40)
    curve_episodes: int = 64        # validation episodes per agent at each learning-curve snapshot
    fewshot_grid: tuple[int, ...] = (10, 100, 1000)  # the new agent's episodes N of `reproduce fewshot`
    # Episodes N per training agent of `reproduce transfer`; N = the data preset's small size is Table 1's data.
    transfer_grid: tuple[int, ...] = (30, 1000)
    # Episodes N per training agent of Figure 1 (none: the data preset's small size); each N is a panel. SHORTFALL:
    # the N the transfer study finds on validation layouts (drawn once its validation results are done in --out).
    figure1_grid: tuple[int | str, ...] = ()
    # The agents Figure 1 trains single-agent planners for and shows (none: every training agent); the paper's
    # figure is the standard agent's alone.
    figure1_agents: tuple[str, ...] = ()
    # The finetuning budget: fixed steps for every model (the paper's protocol), else the windows every
    # finetuning run sees, IL or planner alike (:meth:`finetune_steps_for`).
    finetune_steps: int | None = None
    finetune_samples: int | None = None
    # Every planner (finetuned ones too) is distilled into one network evaluation before it is evaluated (these
    # TrainConfig fields: the distillation's budget; None or {}: evaluated as trained, at the inference's NFE).
    # Learning-curve snapshots and the NFE study are evaluated as trained.
    distill: dict | None = None
    extra: dict = field(default_factory=dict)
    # Per-level changes (``level -> {field: value}``, dict fields merged): what was measured best on that
    # level's validation layouts. ``warm_start`` names a level whose planner of the same recipe each of this
    # level's planners starts from (a stage of its own, on that level's data).
    levels: dict = field(default_factory=dict)
    warm_start: str | None = None
    warm_start_preset: "ReproducePreset | None" = None  # that level's preset (set by :meth:`for_level`)

    def for_level(self, level: str) -> "ReproducePreset":
        """This preset as it runs on ``level``: the level's changes merged in."""
        changes = self.levels.get(level, {})
        merged = {name: {**getattr(self, name), **value} if isinstance(getattr(self, name), dict)
                  and isinstance(value, dict) else value for name, value in changes.items()}
        source = merged.get("warm_start")
        if source == level:
            raise UcapError(f"the {level} preset warm-starts its planners from its own level")
        inference = merged.get("inference", self.inference)
        if inference == INFERENCE_PRESETS["efficient"]:  # the efficient protocol as measured best on this level
            merged["inference"] = get_inference("efficient", level)
        return replace(self, **merged, levels={}, warm_start_preset=self.for_level(source) if source else None)

    def finetune_steps_for(self, batch_size: int) -> int:
        """Finetuning steps of a model trained with batches of ``batch_size``: the fixed steps, else the
        samples over the batch. The pooled IL policies and planners of a preset see the same number of
        samples (IL in fewer, larger batches), so finetuning by samples gives both the same share of data."""
        if self.finetune_steps:
            return self.finetune_steps
        if not self.finetune_samples:
            raise UcapError("a preset needs finetune_steps or finetune_samples")
        return max(1, self.finetune_samples // batch_size)

    def with_overrides(self, **overrides) -> "ReproducePreset":
        return replace(self, **{k: v for k, v in overrides.items() if v is not None})


def scale_settings(scale: str, **more: dict) -> dict:
    """The per-level changes of run scale ``scale`` (:data:`ucap.core.level_settings.LEVEL_SETTINGS`), with
    ``more`` (``level=changes``; ``goto_distractor`` for ``goto-distractor``): what only the pipelines change."""
    levels = {level: dict(settings[scale]) for level, settings in LEVEL_SETTINGS.items() if scale in settings}
    for name, changes in more.items():
        levels.setdefault(name.replace("_", "-"), {}).update(changes)
    return levels


PRESETS = {
    # Sized for `make demo` in about 5 minutes on 2 cores: the planners' training is the longest path through
    # the pipeline and UCAP's evaluations the largest share of the rest.
    "demo": ReproducePreset(
        data="demo", seeds=1, episodes=12, finetune_samples=9_600,
        planner={"steps": 600, "val_every": 300, "ckpt_every": 300, "snapshot_steps": (300, 600)},
        ivd={"steps": 200, "channels": 32, "val_every": 200, "ckpt_every": 200},
        il={"steps": 200, "batch_size": 128, "val_every": 100, "ckpt_every": 100, "snapshot_steps": (100, 200)},
        nfe_grid=(3, 5, 10, 20), curve_episodes=8, transfer_grid=(30, 500)),
    # The trainers' own defaults, plus learning-curve snapshots; finetuning sees half the pooled runs' windows.
    # Distillation: 500 steps held on goto-distractor's validation layouts and embodiments (+0.043, +0.002 against
    # the 10-NFE planner) and on the maze's validation layouts (+0.017 against 20 NFE):
    # docs/experiments/distillation.md.
    "quick": ReproducePreset(data="quick", seeds=2, episodes=256, finetune_samples=256_000,
                             planner={"snapshot_steps": (1000, 2000, 4000, 8000)}, ivd={},
                             distill={"steps": 500, "val_every": 250, "ckpt_every": 250},
                             il={"snapshot_steps": (250, 1000, 2500, 5000, 10_000)},
                             fewshot_grid=(10, 30, 100, 300, 1000),  # 5,000 (all of <agent>-train): Table 1
                             transfer_grid=(30, 100, 300, 1000, 5000),
                             # Figure 1 on 8x8 where single-agent planners fall short, and at the full size
                             levels=scale_settings("quick", goto_distractor={"figure1_grid": (SHORTFALL, 5000)})),
    "paper": ReproducePreset(
        data="paper", seeds=4, episodes=512, finetune_steps=20000,
        inference=INFERENCE_PRESETS["reference"],
        planner={"preset": "reference", "steps": 500_000, "val_every": 10_000, "ckpt_every": 10_000},
        ivd={"steps": 20_000, "channels": 128, "val_every": 2000, "ckpt_every": 2000},
        il={"steps": 100_000, "channels": 128, "val_every": 5000, "ckpt_every": 5000},
        nfe_grid=(5, 10, 20, 40, 79, 127), fewshot_grid=(10, 100, 1000, 10_000, 90_000),
        transfer_grid=(100, 1000, 10_000, 90_000)),
}


def get_preset(name: str) -> ReproducePreset:
    if name not in PRESETS:
        raise UcapError(f"unknown preset {name!r}; known: {', '.join(PRESETS)}")
    return PRESETS[name]
