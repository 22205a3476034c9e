"""What each kind of stage does: thin wrappers around ucap's library calls.

Each job is ``job(config, inputs, out) -> result`` with ``inputs`` the stage
directories of its input stages. Datasets live in the ``data`` stage as
``<data>/<level>/<name>.zarr`` (:func:`ucap.data.presets.build_preset`).

A network stage's config has a ``device`` (where it runs, not part of its
key). Each job builds its configs with the same function that gives its
:data:`RECIPES` entry (the fully resolved configs its key hashes), and
:func:`code` lists the source files whose code makes its result (derived from
the import graph); see
:mod:`ucap.experiments.stages` for the key rule.
"""

from __future__ import annotations

from dataclasses import asdict
from functools import lru_cache
from pathlib import Path

from ucap.core.errors import UcapError
from ucap.core.imports import closure


def _dataset(inputs: dict[str, Path], level: str, name: str) -> str:
    from ucap.data.presets import dataset_path

    return str(dataset_path(inputs["data"], level, name))


def _device(config: dict) -> str:
    return config.get("device", "auto")


# --- the configs each job builds (shared by the job and its recipe) ----------------------------

def _data_recipe(config: dict, inputs: dict, out: Path) -> dict:
    """Every dataset the preset builds, each :class:`GenerationConfig` resolved, the preset's sizes and the
    agents' actions (a redefined agent is another dataset)."""
    from ucap.core.embodiments import get_embodiment
    from ucap.data.presets import preset_jobs, preset_sizes

    agents = [*config["train_agents"], *config["heldout_agents"]]
    jobs = preset_jobs(config["preset"], config["level"], agents, seed=config["seed"])
    return {**config, "sizes": asdict(preset_sizes(config["preset"], config["level"])),
            "datasets": {stem: job.to_dict() for stem, job in jobs.items()},
            "embodiments": [get_embodiment(a).to_dict() for a in agents]}


def _ivd_config(config: dict, inputs: dict, out: Path):
    from ucap.train.ivd import IVDTrainConfig

    level, agent = config["level"], config["agent"]
    data, val = config.get("dataset", f"{agent}-train"), config.get("val", f"{agent}-val")  # universal: the pool
    return IVDTrainConfig(data=_dataset(inputs, level, data), val_data=_dataset(inputs, level, val),
                          out=str(out), agent=agent, **config["train"], device=_device(config))


def _planner_config(config: dict, inputs: dict, out: Path):
    from ucap.train.planner import TrainConfig, apply_preset

    level, train = config["level"], config["train"]
    extra = {"examples": _dataset(inputs, level, "examples")} if train.get("conditioning") == "example" else {}
    if "warm_start" in inputs:  # another level's planner (the preset's warm_start)
        extra["warm_start"] = str(inputs["warm_start"])
    cfg = TrainConfig(data=_dataset(inputs, level, config["dataset"]), val_data=_dataset(inputs, level, config["val"]),
                      out=str(out), **train, **extra, device=_device(config))
    return apply_preset(cfg, set(train) | {"device"})


def _distill_config(config: dict, inputs: dict, out: Path):
    """The distillation of the ``model`` input on the data it was trained on: a planner stage's dataset, or a
    finetuned planner's mix of its agent's episodes and the replayed pool (with its focus and replayed share,
    as its run recorded them). It starts from that planner's weights and network
    (:func:`ucap.train.planner.train_planner` with ``distill``)."""
    from ucap.train.planner import TrainConfig, apply_preset

    level, train, teacher = config["level"], config["train"], inputs["model"]
    if "dataset" in config:
        data = {"data": _dataset(inputs, level, config["dataset"]), "val_data": _dataset(inputs, level, config["val"])}
    else:
        teacher = teacher / "run"
        data = {"data": "<the finetuning mix>", "val_data": None}
        if teacher.is_dir():  # the job (a recipe's paths are placeholders)
            from ucap.core.runtime import load_checkpoint
            from ucap.models.planner.checkpoint import CHECKPOINT_FORMAT, saved_train_config

            saved = saved_train_config(load_checkpoint(teacher / "best.pt", CHECKPOINT_FORMAT))
            data = {k: saved[k] for k in ("data", "val_data", "focus", "replay_fraction")}
            name = Path(saved["data"]).name  # found where this run keeps its stages, if they were moved
            here = [inputs["model"] / name, Path(_dataset(inputs, level, Path(name).stem))]
            data["data"] = str(next((p for p in here if p.exists()), saved["data"]))
    if config.get("examples"):  # an example-conditioned planner reads its example trajectories
        data["examples"] = _dataset(inputs, level, "examples")
    cfg = TrainConfig(**data, out=str(out), distill=str(teacher), **train, device=_device(config))
    return apply_preset(cfg, set(train) | {"device"})


def _il_config(config: dict, inputs: dict, out: Path):
    from ucap.train.il import ILTrainConfig

    level = config["level"]
    return ILTrainConfig(data=_dataset(inputs, level, config["dataset"]), val_data=_dataset(inputs, level, config["val"]),
                         out=str(out), **config["train"], device=_device(config))


def _inference(config: dict):
    from ucap.act.methods import InferenceConfig

    return InferenceConfig(**config.get("inference", {}), device=_device(config))


def _dynamics_config(config: dict, inputs: dict, out: Path):
    """The learned dynamics of a pipeline: the training agents' pooled data, plus the first episodes of each
    evaluated agent with a primitive no training agent has (inputs ``episodes:<agent>``)."""
    from ucap.models.dynamics import DynamicsTrainConfig

    level = config["level"]
    extra = [_episodes_path(path, {"level": level, "agent": name.split(":", 1)[1], "episodes": n})
             for name, path in sorted(inputs.items()) if name.startswith("episodes:")
             for n in [config["new_agent_episodes"]]]
    return DynamicsTrainConfig(data=",".join([_dataset(inputs, level, config["dataset"]), *extra]), out=str(out),
                               val_data=",".join(_dataset(inputs, level, v) for v in config["val"]))


def _evaluate_recipe(config: dict, inputs: dict, out: Path) -> dict:
    return {**config, "inference": _inference(config).to_dict()} if config["method"] == "ucap" else dict(config)


def _episodes_config(config: dict):
    """A few-shot stage's first ``episodes`` episodes of ``agent``'s training stream (generation is
    prefix-stable: the first episodes of ``<agent>-train`` when the seed is the data stage's)."""
    from ucap.data.generate import GenerationConfig

    return GenerationConfig(config["level"], config["agent"], config["episodes"], split="train", seed=config["seed"])


def _episodes_path(root: Path, config: dict) -> str:
    """Where a ``fewshot-data`` stage at ``root`` keeps its dataset: ``<level>/<agent>-first<N>.zarr``."""
    from ucap.data.presets import dataset_path

    return str(dataset_path(root, config["level"], f"{config['agent']}-first{config['episodes']}"))


def _episodes(inputs: dict, config: dict) -> str:
    """The dataset of the ``fewshot-data`` stage a few-shot stage reads (its input ``episodes``)."""
    return _episodes_path(inputs["episodes"], config)


def _fewshot_ivd_config(config: dict, inputs: dict, out: Path):
    """A new agent's IVD on its N episodes alone: no ``val_data``, so every 20th of them is held out to
    pick ``best.pt`` (:func:`ucap.train.loop.open_run`) and no other episode of the agent is used."""
    from ucap.train.ivd import IVDTrainConfig

    return IVDTrainConfig(data=_episodes(inputs, config), val_data=None, out=str(out), agent=config["agent"],
                          **config["train"], device=_device(config))


def _fewshot_data_recipe(config: dict, inputs: dict, out: Path) -> dict:
    from ucap.core.embodiments import get_embodiment

    return {**_episodes_config(config).to_dict(), "embodiment": get_embodiment(config["agent"]).to_dict()}


def _subset_first(config: dict, inputs: dict) -> dict[str, str]:
    """Each training agent's first N episodes: its ``fewshot-data`` input ``episodes:<agent>``."""
    return {a: _episodes_path(inputs[f"episodes:{a}"], {"level": config["level"], "agent": a,
                                                       "episodes": config["episodes"]}) for a in config["agents"]}


#: ``kind -> recipe(config, inputs, out)``: what a stage's key hashes besides its code and its inputs' keys.
#: A finetuning run's training config is its source model's (that stage's key) with the steps and agent here.
RECIPES = {
    "data": _data_recipe,
    "ivd": lambda config, inputs, out: _ivd_config(config, inputs, out).to_dict(),
    "planner": lambda config, inputs, out: _planner_config(config, inputs, out).to_dict(),
    "distill": lambda config, inputs, out: _distill_config(config, inputs, out).to_dict(),
    "il": lambda config, inputs, out: _il_config(config, inputs, out).to_dict(),
    "finetune": lambda config, inputs, out: dict(config),
    "evaluate": _evaluate_recipe,
    "dynamics": lambda config, inputs, out: _dynamics_config(config, inputs, out).to_dict(),
    # Few-shot (experiments/fewshot.py). The IVD's accuracy is also measured on the data stage's
    # ``<agent>-val`` (never trained or selected on).
    "fewshot-data": _fewshot_data_recipe,
    "fewshot-ivd": lambda config, inputs, out: {**_fewshot_ivd_config(config, inputs, out).to_dict(),
                                                "accuracy_on": f"{config['agent']}-val"},
    "fewshot-finetune": lambda config, inputs, out: dict(config),
    # Views of the data stage (its inputs' keys say what they view): experiments/transfer.py.
    "subset": lambda config, inputs, out: dict(config),
}

# --- the code each kind runs (files and folders under src/ucap) --------------------------------

#: The modules each kind of stage runs its work through. Its code (:func:`code`) is every source file they reach
#: in the import graph (:func:`ucap.core.imports.closure`), so a change to one of them rebuilds those stages.
_TRAINERS = {"ivd": "ucap.train.ivd", "planner": "ucap.train.planner", "il": "ucap.train.il"}
_EVALUATION = ("ucap.eval.evaluate", "ucap.act.methods")
ENTRIES = {
    "data": ("ucap.data.presets",),
    **{kind: (trainer,) for kind, trainer in _TRAINERS.items()},
    "distill": (_TRAINERS["planner"],),
    **{f"finetune {kind}": ("ucap.train.finetune", _TRAINERS[kind]) for kind in ("planner", "il")},
    **{f"evaluate {method}": _EVALUATION for method in ("ucap", "grounded-path", "learned-path", "il")},
    "dynamics": ("ucap.models.dynamics",),
    "fewshot-data": ("ucap.data.generate",),
    "subset": ("ucap.data.presets",),
    "fewshot-ivd": (_TRAINERS["ivd"],),
    **{f"fewshot-finetune {kind}": ("ucap.train.finetune", _TRAINERS[kind]) for kind in ("planner", "il")},
}
@lru_cache(maxsize=1)
def code() -> dict[str, tuple[str, ...]]:
    """The source files whose code makes each kind of stage's result (read from the source once, when a key is
    first asked for, not at import: a command that computes no key does not pay for it)."""
    return {kind: closure(entries) for kind, entries in ENTRIES.items()}


def code_of(kind: str, config: dict) -> tuple[str, ...]:
    """:func:`code` of a stage: finetuning and evaluation run the code of the model kind they read."""
    variant = {"finetune": config.get("model"), "fewshot-finetune": config.get("model"),
               "evaluate": config.get("method")}.get(kind)
    name = f"{kind} {variant}" if variant else kind
    if name not in code():
        raise UcapError(f"no code is known for a {name} stage (ucap.experiments.jobs.ENTRIES)")
    return code()[name]


# --- the jobs ------------------------------------------------------------------------------------

def data(config: dict, inputs: dict, out: Path) -> dict:
    from ucap.data.presets import build_preset

    paths = build_preset(config["preset"], config["level"], out, workers=config.get("workers"), seed=config["seed"],
                         train_agents=config["train_agents"], heldout_agents=config["heldout_agents"])
    return {"datasets": sorted(paths)}


def ivd(config: dict, inputs: dict, out: Path) -> dict:
    from ucap.core.runtime import run_budget
    from ucap.models.ivd import CHECKPOINT_FORMAT, IVD
    from ucap.train.ivd import train_ivd

    path = train_ivd(_ivd_config(config, inputs, out), config["agent"], resume=True, progress=False)
    return {"val_accuracy": IVD.load(path).metrics.get("val_accuracy"), **run_budget(path, CHECKPOINT_FORMAT)}


def _train_planner(train_config) -> dict:
    """Train (or resume) one planner run; its budget."""
    from ucap.core.runtime import run_budget
    from ucap.models.planner.checkpoint import CHECKPOINT_FORMAT
    from ucap.train.planner import train_planner

    return run_budget(train_planner(train_config, resume=True, progress=False), CHECKPOINT_FORMAT)


def planner(config: dict, inputs: dict, out: Path) -> dict:
    return _train_planner(_planner_config(config, inputs, out))


def distill(config: dict, inputs: dict, out: Path) -> dict:
    return _train_planner(_distill_config(config, inputs, out))


def il(config: dict, inputs: dict, out: Path) -> dict:
    from ucap.core.runtime import run_budget
    from ucap.models.il import CHECKPOINT_FORMAT
    from ucap.train.il import train_il

    return run_budget(train_il(_il_config(config, inputs, out), resume=True, progress=False), CHECKPOINT_FORMAT)


def finetune(config: dict, inputs: dict, out: Path) -> dict:
    from ucap.core.runtime import run_budget
    from ucap.train.finetune import finetune as run

    agent = config["agent"]
    path = run(config["model"], inputs["model"], _dataset(inputs, config["level"], f"{agent}-train"), agent,
               out / "run", steps=config["steps"], progress=False, device=_device(config))
    if config["model"] == "planner":
        from ucap.models.planner.checkpoint import CHECKPOINT_FORMAT
    else:
        from ucap.models.il import CHECKPOINT_FORMAT
    return run_budget(path, CHECKPOINT_FORMAT)


def evaluate(config: dict, inputs: dict, out: Path) -> dict:
    """Evaluate the ``model`` input (a planner with ``ivd:<agent>`` inputs, or an IL policy)."""
    from ucap.act.methods import build_method
    from ucap.eval.evaluate import evaluate as run
    from ucap.eval.evaluate import write_report

    model = inputs["model"] / "run" if (inputs["model"] / "run").exists() else inputs["model"]
    if config.get("checkpoint"):
        model = model / config["checkpoint"]
    ivds = [path for name, path in sorted(inputs.items()) if name.startswith("ivd:")]
    if config["method"] == "ucap":
        examples = str(inputs["data"] / config["level"] / "examples.zarr") if config["examples"] else None
        inference = _inference(config).with_overrides(examples=examples)
        method = build_method(config["level"], planner=model, ivd=ivds, inference=inference,
                              dynamics_model=inputs.get("dynamics"))
    elif config["method"] == "grounded-path":
        method = build_method(config["level"], planner=model, grounded_path=True, inference=_inference(config))
    elif config["method"] == "learned-path":
        method = build_method(config["level"], planner=model, learned_path=True, dynamics_model=inputs["dynamics"],
                              inference=_inference(config))
    else:
        method = build_method(config["level"], policy=model, inference=_inference(config))  # on its device
    report = run(config["level"], config["agents"], method.make, method.name, episodes=config["episodes"],
                 config={**method.config, "stage": str(out)}, split=config.get("split", "test"))
    write_report(report, out / "report.json")
    return {agent: r["success_rate"] for agent, r in report["results"].items()}


# --- few-shot jobs (experiments/fewshot.py) -------------------------------------------------------

def fewshot_data(config: dict, inputs: dict, out: Path) -> dict:
    from ucap.data.generate import generate
    from ucap.data.store import open_dataset

    path = generate(_episodes_config(config), _episodes_path(out, config), workers=config.get("workers"))
    return {"episodes": open_dataset(path).num_episodes}


def fewshot_ivd(config: dict, inputs: dict, out: Path) -> dict:
    """Train the IVD on the N episodes, then measure it on ``<agent>-val`` (what the curve shows); its
    own held-out episodes, which chose ``best.pt``, give ``heldout_accuracy``."""
    import numpy as np

    from ucap.core.runtime import run_budget
    from ucap.data.store import open_dataset
    from ucap.models.ivd import CHECKPOINT_FORMAT, IVD, accuracy
    from ucap.train.ivd import train_ivd

    path = train_ivd(_fewshot_ivd_config(config, inputs, out), config["agent"], resume=True, progress=False)
    model = IVD.load(path)
    val = open_dataset(_dataset(inputs, config["level"], f"{config['agent']}-val"))
    val_accuracy, _ = accuracy(model.net, val, np.flatnonzero(val.agents == model.embodiment.id))
    return {"val_accuracy": val_accuracy, "heldout_accuracy": model.metrics.get("val_accuracy"),
            **run_budget(path, CHECKPOINT_FORMAT)}


def fewshot_finetune(config: dict, inputs: dict, out: Path) -> dict:
    """:func:`ucap.train.finetune.finetune` on the N episodes (replaying the source's data), into ``out/run``."""
    from ucap.core.runtime import run_budget
    from ucap.train.finetune import finetune as run

    path = run(config["model"], inputs["model"], _episodes(inputs, config), config["agent"], out / "run",
               steps=config["steps"], progress=False, device=_device(config),
               replay_fraction=config["replay_fraction"])
    if config["model"] == "planner":
        from ucap.models.planner.checkpoint import CHECKPOINT_FORMAT
    else:
        from ucap.models.il import CHECKPOINT_FORMAT
    return run_budget(path, CHECKPOINT_FORMAT)


def dynamics(config: dict, inputs: dict, out: Path) -> dict:
    """Learn the dynamics model into ``out``; its next-pose accuracy per agent on the validation sets."""
    from ucap.models.dynamics import train_dynamics

    _, accuracy = train_dynamics(_dynamics_config(config, inputs, out), progress=False)
    return {"accuracy": accuracy}


def subset(config: dict, inputs: dict, out: Path) -> dict:
    """The data stage seen with each training agent's first N episodes as its training data
    (:func:`ucap.data.presets.build_subset`); the episodes per agent of the pooled set."""
    from ucap.data.presets import build_subset
    from ucap.data.store import open_dataset

    paths = build_subset(inputs["data"], config["level"], _subset_first(config, inputs), out)
    return {"datasets": sorted(paths), "agent_counts": open_dataset(paths["pooled-train"]).attrs["agent_counts"]}


JOBS = {"data": data, "ivd": ivd, "planner": planner, "distill": distill, "il": il, "finetune": finetune, "evaluate": evaluate,
        "dynamics": dynamics,
        "fewshot-data": fewshot_data, "fewshot-ivd": fewshot_ivd, "fewshot-finetune": fewshot_finetune,
        "subset": subset}
#: Stages that continue from their own partial output (generation blocks, training checkpoints).
RESUMABLE = {"data", "ivd", "planner", "distill", "il", "fewshot-data", "fewshot-ivd"}
