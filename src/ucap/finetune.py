"""Finetuning pooled models on one (unseen) agent's own data: the paper's protocol for agents 6 and 7.

The same data and the same budget for IL and UCAP, so the comparison is fair:
a finetuning run continues from a pooled model's weights on the target
agent's training dataset for the preset's number of steps (the
authors' code). For the planner the agent also needs its own IVD (trained on
that same dataset, ``ucap train ivd``). A ``heads`` policy gains a new head
for the agent (the other heads receive no gradient); a ``union`` policy uses
the agent's slot of its agent input.
"""

from __future__ import annotations

import json
from dataclasses import fields
from pathlib import Path

from ucap.embodiments import get_embodiment
from ucap.errors import UcapError
from ucap.pretrained import resolve
from ucap.training import load_checkpoint, resolve_device

def _best(path: str | Path, kind: str) -> Path:
    path = Path(resolve(path, kind))  # pretrained:<name> too
    return path / "best.pt" if path.is_dir() else path


def _same_level(init: dict, source, dataset) -> dict:
    """A model finetunes on data of its own level (another level's layouts, often another grid)."""
    if init["level"] != dataset.level:
        raise UcapError(f"--from {source} was trained on {init['level']}, the data {dataset.path} is of "
                        f"{dataset.level}; finetune on the agent's dataset of the model's level")
    return init


def finetune(kind: str, source: str | Path, data: str | Path, agent, out: str | Path, steps: int | None = None,
             preset: str = "quick", progress: bool = True, device: str = "auto") -> Path:
    """Continue training the model at ``source`` on ``agent``'s episodes of ``data`` into ``out``, for
    ``steps`` (default: the run scale ``preset``'s finetuning steps, the same for IL and the planner), on
    ``device`` (this machine's choice, not the device the source run was trained on)."""
    from ucap.experiments.presets import get_preset

    resolve_device(device)  # a missing GPU fails before any data is read
    steps = steps or get_preset(preset).finetune_steps
    emb = get_embodiment(agent)
    from ucap.data import open_dataset
    dataset = open_dataset(data)
    if emb.id not in set(dataset.agents.tolist()):
        raise UcapError(f"{data} has no episodes of agent {emb.name!r}; finetune on the agent's own dataset")
    if kind == "il":
        from ucap.baselines import CHECKPOINT_FORMAT, ILTrainConfig, train_il
        init = _same_level(load_checkpoint(_best(source, "policy"), CHECKPOINT_FORMAT), source, dataset)
        saved = json.loads(init["train_config"])
        if saved["variant"] == "sa" and saved.get("agent") not in (None, emb.name):
            raise UcapError("an sa policy has its own agent's action space: finetune a union or heads policy")
        keep = {f.name for f in fields(ILTrainConfig)} - {"data", "out", "steps", "val_data", "agent", "warmup",
                                                          "device"}
        config = ILTrainConfig(**{k: v for k, v in saved.items() if k in keep}, data=str(data), out=str(out),
                               steps=steps, agent=emb.name, warmup=0, device=device)
        return train_il(config, progress=progress, init=init)
    if kind == "planner":
        from ucap.planner.checkpoint import CHECKPOINT_FORMAT, saved_train_config
        from ucap.planner.train import TrainConfig, train_planner
        if set(dataset.agents.tolist()) != {emb.id}:
            raise UcapError(f"finetune the planner on {emb.name}'s own dataset (this one has other agents too)")
        init = _same_level(load_checkpoint(_best(source, "planner"), CHECKPOINT_FORMAT), source, dataset)
        saved = saved_train_config(init)
        keep = {f.name for f in fields(TrainConfig)} - {"data", "out", "steps", "val_data", "warmup", "device"}
        config = TrainConfig(**{k: v for k, v in saved.items() if k in keep}, data=str(data), out=str(out),
                             steps=steps, warmup=0, device=device)
        return train_planner(config, progress=progress, init=init)
    raise UcapError(f"unknown model kind {kind!r}: use il or planner")
