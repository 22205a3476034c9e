"""What each kind of stage does: thin wrappers around ucap's library calls.

Each job is ``job(config, inputs, out) -> result`` with ``inputs`` the stage
directories of its input stages. Datasets live in the ``data`` stage as
``<data>/<level>/<name>.zarr`` (:func:`ucap.data.presets.build_preset`).
"""

from __future__ import annotations

from pathlib import Path


def _dataset(inputs: dict[str, Path], level: str, name: str) -> str:
    from ucap.data.presets import dataset_path

    return str(dataset_path(inputs["data"], level, name))


def data(config: dict, inputs: dict, out: Path) -> dict:
    from ucap.data.presets import build_preset

    paths = build_preset(config["preset"], config["level"], out, workers=config.get("workers"), seed=config["seed"])
    return {"datasets": sorted(paths)}


def ivd(config: dict, inputs: dict, out: Path) -> dict:
    from ucap.ivd import IVD, IVDTrainConfig, train_ivd

    level, agent = config["level"], config["agent"]
    cfg = IVDTrainConfig(data=_dataset(inputs, level, f"{agent}-train"), val_data=_dataset(inputs, level, f"{agent}-val"),
                         out=str(out), agent=agent, **config["train"])
    path = train_ivd(cfg, agent, resume=True, progress=False)
    return {"val_accuracy": IVD.load(path).metrics.get("val_accuracy")}


def planner(config: dict, inputs: dict, out: Path) -> dict:
    from ucap.planner.train import TrainConfig, apply_preset, train_planner

    level = config["level"]
    extra = {"examples": _dataset(inputs, level, "examples")} if config["train"].get(
        "conditioning") == "example" else {}
    cfg = TrainConfig(data=_dataset(inputs, level, config["dataset"]), val_data=_dataset(inputs, level, config["val"]),
                      out=str(out), **config["train"], **extra)
    train_planner(apply_preset(cfg, set(config["train"])), resume=True, progress=False)
    return {}


def il(config: dict, inputs: dict, out: Path) -> dict:
    from ucap.baselines import ILTrainConfig, train_il

    level = config["level"]
    cfg = ILTrainConfig(data=_dataset(inputs, level, config["dataset"]), val_data=_dataset(inputs, level, config["val"]),
                        out=str(out), **config["train"])
    train_il(cfg, resume=True, progress=False)
    return {}


def finetune(config: dict, inputs: dict, out: Path) -> dict:
    from ucap.finetune import finetune as run

    agent = config["agent"]
    run(config["model"], inputs["model"], _dataset(inputs, config["level"], f"{agent}-train"), agent, out / "run",
        steps=config["steps"], progress=False)
    return {}


def evaluate(config: dict, inputs: dict, out: Path) -> dict:
    """Evaluate the ``model`` input (a planner with ``ivd:<agent>`` inputs, or an IL policy)."""
    from ucap.evaluate import evaluate as run, write_report
    from ucap.methods import InferenceConfig, build_method

    model = inputs["model"] / "run" if (inputs["model"] / "run").exists() else inputs["model"]
    ivds = [path for name, path in sorted(inputs.items()) if name.startswith("ivd:")]
    if config["method"] == "ucap":
        examples = str(inputs["data"] / config["level"] / "examples.zarr") if config["examples"] else None
        inference = InferenceConfig(**config["inference"]).with_overrides(examples=examples)
        method = build_method(config["level"], planner=model, ivd=ivds, inference=inference)
    else:
        method = build_method(config["level"], policy=model)
    report = run(config["level"], config["agents"], method.make, method.name, episodes=config["episodes"],
                 config={**method.config, "stage": str(out)})
    write_report(report, out / "report.json")
    return {agent: r["success_rate"] for agent, r in report["results"].items()}


JOBS = {"data": data, "ivd": ivd, "planner": planner, "il": il, "finetune": finetune, "evaluate": evaluate}
#: Stages that continue from their own partial output (generation blocks, training checkpoints).
RESUMABLE = {"data", "ivd", "planner", "il"}
