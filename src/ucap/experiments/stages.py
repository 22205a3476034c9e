"""Pipeline stages, cached by content.

A :class:`Stage` is one unit of work (build the datasets, train one IVD, train
one planner, evaluate one model...) described by its ``kind``, a JSON-able
``config`` and the stages it reads (``inputs``). Its **key** is a hash of
all three, the inputs by *their* keys, so it names the exact recipe of its
result. A stage lives in ``ROOT/stages/<kind>-<key>/`` and is done when that
directory holds ``stage.json``, written last. Hence:

* running a pipeline again reuses every finished stage;
* changing one setting changes that stage's key and the keys of everything
  downstream of it, which are rebuilt; nothing else is;
* a stage whose inputs changed is never reused, because its key changed.

An interrupted stage has no ``stage.json``: training stages resume from their
last checkpoint, the others start again.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

from ucap.errors import UcapError


@dataclass(frozen=True, eq=False)
class Stage:
    kind: str
    config: dict
    inputs: dict[str, "Stage"] = field(default_factory=dict)
    label: str = ""  # for progress messages only (not part of the key)

    @property
    def key(self) -> str:
        recipe = {"kind": self.kind, "config": self.config,
                  "inputs": {name: stage.key for name, stage in sorted(self.inputs.items())}}
        return hashlib.sha256(json.dumps(recipe, sort_keys=True).encode()).hexdigest()[:16]

    def path(self, root: str | Path) -> Path:
        return Path(root) / "stages" / f"{self.kind}-{self.key}"

    def done(self, root: str | Path) -> bool:
        return (self.path(root) / "stage.json").exists()

    def result(self, root: str | Path) -> dict:
        return json.loads((self.path(root) / "stage.json").read_text())["result"]


def run_stage(kind: str, config: dict, inputs: dict[str, str], out: str, threads: int = 0) -> dict:
    """Run one stage in this process (what executors call); returns its result.

    ``inputs`` maps input names to their stage directories. ``threads`` caps
    torch's intra-op threads so parallel jobs do not oversubscribe the cores.
    """
    import torch

    if threads:
        torch.set_num_threads(threads)
    from ucap.experiments.jobs import JOBS, RESUMABLE

    if kind not in JOBS:
        raise UcapError(f"unknown stage kind {kind!r}")
    out_path = Path(out)
    if out_path.exists() and kind not in RESUMABLE:
        shutil.rmtree(out_path)  # a half-done non-resumable stage starts again
    out_path.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    result = JOBS[kind](config, {k: Path(v) for k, v in inputs.items()}, out_path) or {}
    record = {"kind": kind, "config": config, "inputs": inputs, "result": result,
              "seconds": time.perf_counter() - started, "finished": time.strftime("%Y-%m-%d %H:%M:%S")}
    tmp = out_path / "stage.json.tmp"
    tmp.write_text(json.dumps(record, indent=2))
    os.replace(tmp, out_path / "stage.json")
    return result


def closure(stages: list[Stage]) -> list[Stage]:
    """Every stage needed by ``stages``, each once (by key), inputs before the stages that read them."""
    order: list[Stage] = []
    seen: set[str] = set()

    def visit(stage: Stage) -> None:
        if stage.key in seen:
            return
        for dep in stage.inputs.values():
            visit(dep)
        seen.add(stage.key)
        order.append(stage)

    for stage in stages:
        visit(stage)
    return order
