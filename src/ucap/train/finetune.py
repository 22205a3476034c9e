"""Finetuning pooled models on one (unseen) agent's own data: the paper's protocol for agents 6 and 7.

IL and UCAP get the same data and the same budget in windows (``samples``, whatever their batch size), so
the comparison is fair. For the planner the agent also needs its own IVD (``ucap train ivd``). A ``heads``
policy gains a new head for the agent; a ``union`` policy uses the agent's slot of its agent input.

**Replay** (the default): ``replay_fraction`` of every batch comes from the data the model was trained on,
the rest from the new agent's, so the model keeps what it knew; without it (the authors' protocol,
``replay=None``) the pooled models forget the training agents. The two datasets are mixed without copying
frames, next to the run (``OUT-replay.zarr``); validation holds out every 20th episode of the mix, so
``best.pt`` is chosen on both.

**Learning rate**: a cosine schedule from a peak of :data:`LR_SCALE` times the source run's; the paper's
protocol is the source's own (``lr``). Both defaults were chosen on validation layouts
(docs/experiments/finetuning.md).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, fields
from pathlib import Path

from ucap.core.embodiments import get_embodiment
from ucap.core.errors import UcapError
from ucap.core.locks import check_output, refuse_if_locked
from ucap.core.pretrained import resolve
from ucap.core.options import option
from ucap.core.runtime import DEVICE_HELP, load_checkpoint, resolve_device


def _best(path: str | Path, kind: str) -> Path:
    path = Path(resolve(path, kind))  # pretrained:<name> too
    return path / "best.pt" if path.is_dir() else path


def _same_level(init: dict, source, dataset) -> dict:
    """A model finetunes on data of its own level (another level's layouts, often another grid)."""
    if init["level"] != dataset.level:
        raise UcapError(f"--from {source} was trained on {init['level']}, the data {dataset.path} is of "
                        f"{dataset.level}; finetune on the agent's dataset of the model's level")
    return init


REPLAY_SOURCE = "source"  # replay the data the source model was trained on (its run's recorded --data)
#: The replayed share of each finetuning batch, per model kind (chosen on validation layouts).
REPLAY_FRACTION = {"planner": 0.75, "il": 0.5}
#: The finetuning peak learning rate as a share of the source run's, per model kind (chosen there too).
LR_SCALE = {"planner": 0.05, "il": 1.0}


@dataclass(frozen=True)
class FinetuneOptions:
    """How a finetuning run trains (``ucap finetune``'s options; the keyword arguments of :func:`finetune`)."""

    steps: int | None = option(None, "finetuning steps", minimum=1)
    replay: str | None = option(REPLAY_SOURCE, "data replayed in every batch so the model keeps what it knew: "
                                               "source = the data the model was trained on (its run's --data), a "
                                               "dataset path, or none (the agent's data alone, the paper's "
                                               "protocol)", metavar="PATH|source|none")
    replay_fraction: float | None = option(None, "share of each batch from the replayed data", above=0, below=1)
    lr: float | None = option(None, "peak learning rate", above=0)
    device: str = option("auto", DEVICE_HELP)

    #: What each None above stands for, as ``--help`` shows it.
    DEFAULTS = {"steps": "the run scale's finetuning samples in the model's batches, the same for IL and the "
                         "planner: demo 19,200 windows = 150 IL steps of 128 or 300 planner steps of 64; quick "
                         "256,000 windows = 1,000 IL steps of 256 or 4,000 planner steps of 64",
                "replay_fraction": f"{REPLAY_FRACTION['planner']} for a planner, {REPLAY_FRACTION['il']} for IL, "
                                   "each measured best on validation layouts",
                "lr": f"the pooled run's x {LR_SCALE['planner']:g} for a planner, x {LR_SCALE['il']:g} for IL, each "
                      "measured best on validation layouts; the paper's protocol: the pooled run's own"}


def finetune(kind: str, source: str | Path, data: str | Path, agent, out: str | Path, steps: int | None = None,
             samples: int | None = None, progress: bool = True, device: str = "auto",
             replay: str | Path | None = REPLAY_SOURCE, replay_fraction: float | None = None,
             lr: float | None = None) -> Path:
    """Continue training the model at ``source`` on ``agent``'s episodes of ``data`` into ``out``, for
    ``steps``, or ``samples`` windows in the source's batches (the same number for IL and the planner), on
    ``device`` (this machine's choice, not the device the source run was trained on), replaying
    ``replay`` (a dataset, the source's own training data, or None) as ``replay_fraction`` of each batch
    (default: :data:`REPLAY_FRACTION` of the model kind),
    at peak learning rate ``lr`` (default: :data:`LR_SCALE` of the source run's)."""
    if (steps is None) == (samples is None):
        raise UcapError("finetune for a number of steps or of samples (windows), one of the two")
    resolve_device(device)  # a missing GPU fails before any data is read
    check_output(Path(out), directory=True)  # and an unwritable or busy --out before the replay mix is written
    refuse_if_locked(Path(out))
    from ucap.data import open_dataset
    dataset = open_dataset(data)  # first: it registers the agents its episodes were made with
    emb = get_embodiment(agent)
    if emb.id not in set(dataset.agents.tolist()):
        raise UcapError(f"{data} has no episodes of agent {emb.name!r}; finetune on the agent's own dataset")
    if kind not in ("il", "planner"):
        raise UcapError(f"unknown model kind {kind!r}: use il or planner")
    if kind == "il":
        from ucap.models.il import CHECKPOINT_FORMAT, OLD_RUN_DEFAULTS
        from ucap.train.il import ILTrainConfig as Config
        from ucap.train.il import train_il as train
        init = _same_level(load_checkpoint(_best(source, "policy"), CHECKPOINT_FORMAT), source, dataset)
        saved = {**OLD_RUN_DEFAULTS, **json.loads(init["train_config"])}
        if saved["variant"] == "sa" and saved.get("agent") not in (None, emb.name):
            raise UcapError("an sa policy has its own agent's action space: finetune a union or heads policy")
    else:
        from ucap.models.planner.checkpoint import CHECKPOINT_FORMAT, saved_train_config
        from ucap.train.planner import TrainConfig as Config
        from ucap.train.planner import train_planner as train
        init = _same_level(load_checkpoint(_best(source, "planner"), CHECKPOINT_FORMAT), source, dataset)
        saved = saved_train_config(init)
    steps = steps or max(1, samples // saved["batch_size"])
    replayed = None if replay is None else saved["data"] if replay == REPLAY_SOURCE else replay
    replay_set = None if replayed is None else _open_replay(replayed)
    replaying = replay_set is not None and not set(replay_set.agents.tolist()) <= set(dataset.agents.tolist())
    if not replaying and kind == "planner" and set(dataset.agents.tolist()) != {emb.id}:
        raise UcapError(f"finetune the planner on {emb.name}'s own dataset (this one has other agents too)")
    keep = {f.name for f in fields(Config)} - {"data", "out", "steps", "val_data", "agent", "warmup", "device",
                                               "focus", "replay_fraction", "warm_start"}
    settings = {k: v for k, v in saved.items() if k in keep}
    # The source's learning-curve snapshots, where this run reaches them (a snapshot named for a later step or
    # minute than the run lasts would hold its final weights under a misleading name).
    settings.update(snapshot_steps=tuple(k for k in settings.get("snapshot_steps", ()) if k <= steps),
                    snapshot_minutes=())
    if replaying:
        settings.update(data=str(_replay_mix(dataset, replay_set, Path(out))), focus=emb.name,
                        replay_fraction=REPLAY_FRACTION[kind] if replay_fraction is None else replay_fraction)
    else:  # nothing to replay (no replay data, or none of other agents): the agent's data alone
        settings.update(data=str(data), **({"agent": emb.name} if kind == "il" else {}))
    settings["lr"] = lr if lr is not None else LR_SCALE[kind] * saved["lr"]
    config = Config(**settings, out=str(out), steps=steps, warmup=0, device=device)
    return train(config, progress=progress, init=init)


def _open_replay(replayed: str | Path):
    from ucap.data import open_dataset

    try:
        return open_dataset(replayed)
    except UcapError as error:
        raise UcapError(f"replay data: {error} (pass --replay PATH, or --replay none to finetune on the "
                        "agent's data alone)") from None


def _replay_mix(dataset, replay_set, out: Path) -> Path:
    """The new agent's data and the replayed data as one mix beside ``out`` (no frames copied)."""
    from ucap.data.store import write_mix

    mine = {source.path.resolve() for source in dataset.sources}
    if mine <= {source.path.resolve() for source in replay_set.sources}:
        return replay_set.path  # a training agent's own data is in the replay already: focus on it there
    return write_mix([dataset.path, replay_set.path], out.with_name(out.name + "-replay.zarr"))
