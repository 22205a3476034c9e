"""The planner's checkpoint format, and how to read a saved run's configs.

Apart from the trainer so that sampling (:mod:`ucap.act.planner`) can
load a planner without importing the training code.
"""

from __future__ import annotations

import json
from pathlib import Path

from ucap.core.runtime import load_checkpoint as _load_checkpoint
from ucap.models.planner.model import PlannerConfig

CHECKPOINT_FORMAT = "ucap-planner"

#: What runs saved before an option existed used: --text bias, no grounding stage.
OLD_RUN_DEFAULTS = {"text": "bias", "goal_loss": 0.0, "augment": "none", "action_encoding": "mask"}


def load_checkpoint(path: str | Path) -> dict:
    return _load_checkpoint(path, CHECKPOINT_FORMAT)


def saved_planner_config(ckpt: dict) -> PlannerConfig:
    return PlannerConfig.from_dict(json.loads(ckpt["planner_config"]))


def saved_train_config(ckpt: dict) -> dict:
    """The run's training settings, with :data:`OLD_RUN_DEFAULTS` for options it predates."""
    return {**OLD_RUN_DEFAULTS, **json.loads(ckpt["train_config"])}
