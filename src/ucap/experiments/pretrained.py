"""Build a pretrained set: train it through the ``quick`` reproduction stages, then ship its weights.

The models are the stages ``ucap reproduce table1 --preset quick`` trains
(:class:`ucap.experiments.graph.Builder`), so the same ``--work`` directory is
that pipeline's stage cache both ways: the data, the pooled action-space
planner (seed 0), distilled into one network evaluation where the preset distils (as the pipeline
evaluates it), one IVD per paper agent, the IL-CA-Union policy (seed 0)
and the learned dynamics model the default inference snaps plans with.
Each run's ``best.pt`` is then cut to what inference reads (the EMA weights
and the metadata, no optimiser state) in fp16, the dynamics model is copied
as it is (a small JSON table), and the manifest records every file's SHA-256
and the stages it came from.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import torch

from ucap.core.errors import UcapError
from ucap.core.pretrained import MANIFEST, sha256
from ucap.core.runtime import load_checkpoint, save_checkpoint

#: The checkpoint format of each part of a set.
FORMATS = {"planner": "ucap-planner", "ivd": "ucap-ivd", "policy": "ucap-il"}
LIMIT = 10_000_000  # bytes: what a set may add to the package
DTYPE = torch.float16  # not bf16: fp16 keeps 3 more mantissa bits, and numpy (the text vectors) reads it


def stages(level: str, preset: str = "quick") -> dict:
    """The stages a set needs, by the file each one becomes."""
    from ucap.experiments.graph import Builder
    from ucap.experiments.presets import get_preset

    builder = Builder(level, get_preset(preset).for_level(level))
    agents = builder.train_agents + builder.heldout_agents
    planner = builder.planner(0)
    if builder.preset.distill:  # the planner the pipeline evaluates: one network evaluation a plan
        planner = builder.distilled(planner)
    return {"planner/best.pt": planner, "policy/best.pt": builder.il(0, "union"),
            "dynamics/dynamics.json": builder.dynamics(agents),
            **{f"ivd/{agent}/best.pt": builder.ivd(agent) for agent in agents}}


def half(tensors: dict) -> dict:
    """Floating tensors to fp16 (integer buffers as they are); a value fp16 cannot hold is an error."""
    out = {}
    for key, t in tensors.items():
        if t.is_floating_point():
            t = t.to(DTYPE)
            if not torch.isfinite(t).all():
                raise UcapError(f"{key} does not fit in fp16")
        out[key] = t
    return out


def convert(source: Path, target: Path, kind: str) -> None:
    """A run's ``best.pt`` -> the shipped file: the same payload (so the loaders read it unchanged) in fp16."""
    ckpt = load_checkpoint(source, FORMATS[kind])
    ckpt["ema"] = half(ckpt["ema"])
    if "text" in ckpt:
        ckpt["text"] = ckpt["text"].to(DTYPE)
    target.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(target, ckpt)  # with the digest of the fp16 tensors


def write_set(runs: dict[str, Path], out: str | Path, **record) -> Path:
    """Convert each run (shipped file -> its run directory) into ``out`` and write the manifest, with
    ``record`` (how the set was built) in it; the manifest's path."""
    out = Path(out)
    if out.exists():
        shutil.rmtree(out)
    files = {}
    for file, run in runs.items():
        kind = file.split("/")[0]
        if kind == "dynamics":
            (out / file).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(Path(run) / Path(file).name, out / file)
        else:
            convert(Path(run) / "best.pt", out / file, kind)
        files[file] = {"sha256": sha256(out / file), "bytes": (out / file).stat().st_size}
    total = sum(f["bytes"] for f in files.values())
    if total > LIMIT:
        raise UcapError(f"the set is {total / 1e6:.1f} MB, over the {LIMIT / 1e6:.0f} MB a package ships")
    manifest = {"name": out.name, **record, "dtype": str(DTYPE).replace("torch.", ""), "total_bytes": total,
                "files": files}
    (out / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
    return out / MANIFEST


def _commit() -> str | None:
    """The code's commit (short), where it is a git checkout with no uncommitted changes to ``src``."""
    import subprocess

    root = Path(__file__).resolve().parents[3]
    try:
        dirty = subprocess.run(["git", "status", "--porcelain", "src"], cwd=root, capture_output=True, text=True,
                               timeout=30).stdout.strip()
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True,
                              timeout=30).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return head + ("-dirty" if dirty else "") if head else None


def build(level: str, out: str | Path, work: str | Path, preset: str = "quick", workers: int = 2,
          report=print) -> Path:
    """Train (or reuse from ``work``) the stages of the set, convert them into ``out``; the manifest's path."""
    from ucap.experiments.executor import make_executor, run_pipeline
    from ucap.world.envs import get_level

    level = get_level(level).name
    parts = stages(level, preset)
    run_pipeline(list(parts.values()), work, make_executor(None, workers), report=report)
    data = next(iter(parts.values())).inputs["data"]

    def origin(stage) -> dict:  # which cached stage a file came from, and what it cost
        seconds = json.loads((stage.path(work) / "stage.json").read_text())["seconds"]
        return {"stage": f"{stage.kind}-{stage.key}", "seconds": round(seconds)}

    sources = {f"{file} (trained)": origin(stage.inputs["model"])
               for file, stage in parts.items() if stage.kind == "distill"}  # what a distilled planner cost first
    manifest = write_set(
        {file: stage.path(work) for file, stage in parts.items()}, out, level=level, preset=preset,
        built=time.strftime("%Y-%m-%d %H:%M:%S"), commit=_commit(),
        stages={"data": origin(data), **sources, **{file: origin(stage) for file, stage in parts.items()}},
        command=f"python -m ucap.pretrained build --level {level} --preset {preset} --out {out} --work {work} "
                f"--workers {workers}")
    report(f"{len(parts)} files, {json.loads(manifest.read_text())['total_bytes'] / 1e6:.2f} MB in {out}")
    return manifest
