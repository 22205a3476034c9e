"""``ucap info PATH``: what a dataset, run directory, checkpoint, stage or pretrained bundle holds.

Every answer has the same keys where they apply: ``kind``, ``level``, ``agents``, ``observation`` (what the
data's or the model's agents see: ``full``, ``egocentric`` or ``pixels``), ``config`` (the settings that
decide the result), ``steps`` and ``budget`` (samples seen, CPU-minutes, the step validation kept). It reads
only what the writers record (dataset attributes, checkpoint fields, ``stage.json``, the pretrained manifest),
through their own loaders; a dataset's checksums are not recomputed (``ucap data info`` does that).
"""

from __future__ import annotations

import json
from pathlib import Path

from ucap.core.errors import UcapError

#: Checkpoint formats and the model each one is.
MODELS = {"ucap-planner": "planner", "ucap-il": "il policy", "ucap-ivd": "ivd"}


def describe(path: str) -> dict:
    """What ``path`` holds (see the module docstring); a :class:`UcapError` if it holds nothing ucap wrote."""
    from ucap.core.pretrained import is_pretrained

    if is_pretrained(path):
        return _bundle(path)
    p = Path(path)
    if not p.exists():
        raise UcapError(f"{path}: no such file or directory")
    if p.is_file():
        return _checkpoint(p)
    if (p / "zarr.json").exists():
        return _dataset(p)
    if (p / "stage.json").exists():
        return _stage(p)
    if (p / "best.pt").exists():
        return _run(p)
    ivds = sorted(d.name for d in p.iterdir() if (d / "best.pt").exists())
    if ivds:
        return {"path": str(p), "kind": "ivd set", "agents": ivds}
    raise UcapError(f"{path} holds no ucap dataset, run, checkpoint or stage")


def _dataset(path: Path) -> dict:
    from ucap.data.store import open_dataset

    dataset = open_dataset(path)
    summary = dataset.summary(verify=False)
    return {"path": str(path), "kind": f"dataset ({summary['kind']})", "level": summary["level"],
            "agents": summary["agents"], "observation": summary["observation"], "config": dataset.attrs.get("config"),
            "episodes": summary["episodes"], "split": summary["split"], "command": dataset.attrs.get("command")}


def _read_checkpoint(path: Path) -> dict:
    import torch

    from ucap.core.runtime import load_checkpoint

    try:
        found = torch.load(path, map_location="cpu", weights_only=True).get("format")
    except Exception:  # not a torch file, or not a dict
        found = None
    if found not in MODELS:
        raise UcapError(f"{path} is not a ucap checkpoint")
    return load_checkpoint(path, found)  # the loader's own checks, and it registers the model's agents


def _agents(payload: dict) -> list[str] | str:
    """The agents a model acts for: an IVD's one, a policy's, or (a planner) those of its training data."""
    from ucap.core.embodiments import get_embodiment

    if payload.get("agent"):
        return [payload["agent"]]
    policy = json.loads(payload.get("policy_config") or "{}")
    if policy.get("agents"):
        return [get_embodiment(int(a)).name for a in policy["agents"]]
    return "any agent, by its action space" if json.loads(payload.get("planner_config") or "{}").get(
        "conditioning") in ("action-space", "example") else "those of its training data"


def _checkpoint(path: Path) -> dict:
    payload = _read_checkpoint(path)
    train = json.loads(payload["train_config"])
    model = json.loads(payload.get("planner_config") or payload.get("policy_config") or payload.get("ivd_config")
                       or "{}")
    budget = {"samples": payload["step"] * train["batch_size"]}
    if "cpu_seconds" in payload:
        budget["cpu_minutes"] = round(float(payload["cpu_seconds"]) / 60, 1)
    return {"path": str(path), "kind": f"{MODELS[payload['format']]} checkpoint", "level": payload["level"],
            "agents": _agents(payload), "observation": model.get("observation", "full"),
            "config": {"model": model, "train": train}, "steps": payload["step"],
            "budget": budget, "metrics": payload.get("metrics")}


def _run(path: Path) -> dict:
    """A run directory: its best checkpoint, and with ``last.pt`` the whole run's budget."""
    from ucap.core.runtime import run_budget

    info = _checkpoint(path / "best.pt")
    info.update(path=str(path), kind=info["kind"].replace("checkpoint", "run"))
    if (path / "last.pt").exists():
        budget = run_budget(path, {v: k for k, v in MODELS.items()}[info["kind"].removesuffix(" run")])
        info["steps"] = budget.pop("steps")
        info["budget"] = {k: v for k, v in budget.items() if k != "snapshots"}
    return info


def _stage(path: Path) -> dict:
    """A pipeline stage: its record, and what its run or dataset holds."""
    from ucap.core.digests import read_sealed_json  # (ucap.experiments.stages.read_record: a layer above)

    record = read_sealed_json(path / "stage.json", "stage record")
    inner = next((p for p in (path / "run", path) if (p / "best.pt").exists()), None)
    info = _run(inner) if inner else {}
    # ucap.experiments.stages.RECORD_ONLY (a layer above this one): a stage kept as its record alone
    record_only = " (a record: its files are elsewhere, `ucap cache`)" if (path / "record-only").exists() else ""
    return {**info, "path": str(path),
            "kind": f"stage {record['kind']}" + (f" ({info['kind']})" if info else "") + record_only,
            "stage": {"config": record["config"], "seconds": round(record["seconds"]),
                      "finished": record.get("finished"), "result": record.get("result")}}


def _bundle(name: str) -> dict:
    """A pretrained bundle: its manifest, and what each of its models holds."""
    from ucap.core.pretrained import ROOT, manifest

    bundle = manifest(name.split(":", 1)[1])
    root = ROOT / bundle["name"]
    stages = bundle.get("stages", {})
    models = {}
    for part in bundle["files"]:
        origin = stages.get(part, {})
        if part.endswith("best.pt"):
            model = _checkpoint(root / part)
            entry = {k: model[k] for k in ("kind", "agents", "steps", "budget")}
        elif part.endswith("dynamics.json"):
            meta = json.loads((root / part).read_text()).get("meta", {})
            entry = {"kind": "learned dynamics", "sources": [{k: s.get(k) for k in ("episodes", "agents")}
                                                              for s in meta.get("sources", [])],
                     "accuracy": meta.get("accuracy")}
        else:
            continue
        if str(origin.get("stage", "")).startswith("distill-"):  # a planner distilled into one evaluation a plan
            trained = stages.get(f"{part} (trained)", {})
            entry["distilled"] = {"network_evaluations_per_plan": 1, "from": trained.get("stage"),
                                  "trained_seconds": trained.get("seconds")}
        if origin:
            entry["stage"] = origin
        models[part.rsplit("/", 1)[0]] = entry
    return {"path": name, "kind": "pretrained bundle", "level": bundle["level"],
            "agents": sorted(k.split("/", 1)[1] for k in models if k.startswith("ivd/")),
            "config": {"preset": bundle.get("preset"), "dtype": bundle.get("dtype"), "built": bundle.get("built"),
                       "commit": bundle.get("commit"), "command": bundle.get("command")},
            "models": models, "bytes": bundle.get("total_bytes")}


def format_info(info: dict) -> str:
    """``key: value`` lines; nested values as compact JSON."""
    lines = []
    for key, value in info.items():
        if value is None:
            continue
        if isinstance(value, dict) and key in ("models", "stage"):
            lines.append(f"{key}:")
            lines += [f"  {k:<18} {json.dumps(v, default=str)}" for k, v in value.items()]
        else:
            lines.append(f"{key:<20} {value if isinstance(value, (str, int, float)) else json.dumps(value, default=str)}")
    return "\n".join(lines)
