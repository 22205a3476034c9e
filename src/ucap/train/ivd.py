"""Training the IVDs (:mod:`ucap.models.ivd`): cross-entropy on *every* transition of the agent's episodes
(the reference sees one transition per episode per epoch), validated on held-out episodes.

``ucap train ivd --agent all`` trains one IVD per agent present in a (pooled) dataset, in
``DIR/<agent name>/``; ``--agent universal`` trains one IVD for every agent, over all 19 primitives,
each sample's logits masked to its agent's legal actions.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

import torch
import torch.nn.functional as F

from ucap.core.embodiments import get_embodiment
from ucap.core.errors import UcapError
from ucap.core.locks import check_output
from ucap.core.options import option
from ucap.core.resources import check_model_memory
from ucap.models.ivd import CHECKPOINT_FORMAT, UNIVERSAL, IVDConfig, IVDNet, accuracy, action_logits
from ucap.train.loop import (RUN_DIR_HELP, LoopConfig, Run, datasets_opened_once, fit, open_run, open_training_dataset,
                             resumable_batches)

# --- training --------------------------------------------------------------------------------

@dataclass(kw_only=True)
class IVDTrainConfig(LoopConfig):
    data: str = option(help="dataset (plain or pooled)", metavar="PATH")
    out: str = option(help=RUN_DIR_HELP + " (with --agent all: one sub-directory per agent)", metavar="DIR")
    agent: str = option("all", "agent name, id or definition NAME=PRIMITIVE,..., 'all' (one IVD per agent in "
                               "the data) or 'universal' (one IVD for every agent, masked to each one's actions, "
                               "trained on all the data's agents)")
    val_data: str | None = option(None, "validation dataset (none: every 20th episode of the agent is held out)",
                                  metavar="PATH")
    channels: int = option(64, "convolution width", minimum=1, maximum=1024)
    blocks: int = option(1, "residual blocks", minimum=1, maximum=64)
    # Enough for every agent's validation accuracy to plateau (docs/performance.md, "IVDs and the harness").
    steps: int = 600
    batch_size: int = 256
    lr: float = 2e-3
    warmup: int = 50
    log_every: int = 50
    val_every: int = 300
    ckpt_every: int = 300


def train_ivd(config: IVDTrainConfig, agent, resume: bool = False, progress: bool = True,
              stop_at: int | None = None) -> Path:
    """Train one agent's IVD (``agent`` ``universal``: one for every agent of the data) into ``config.out``."""
    run, state = ivd_run(config, agent, resume)
    return fit(run, config, state=state, progress=progress, stop_at=stop_at)


def ivd_run(config: IVDTrainConfig, agent, resume: bool = False) -> tuple[Run, dict | None]:
    """What :func:`train_ivd` hands :func:`ucap.train.loop.fit`: the run and the state it resumes from."""
    universal = agent == UNIVERSAL
    emb = get_embodiment("union" if universal else agent)
    training = open_run(config, CHECKPOINT_FORMAT, agents=None if universal else [emb], resume=resume,
                        same={"agent": emb.name})
    data = training.data
    ivd_config = IVDConfig(agent=emb.name, actions=emb.actions, grid=tuple(data.grid), channels=config.channels,
                           blocks=config.blocks, universal=universal, observation=data.observation)
    local = {a: i for i, a in enumerate(emb.actions)}

    def loss(model, batch, rng, gen):
        actions = batch["actions"][:, 0].tolist()
        if not set(actions) <= local.keys():
            raise UcapError(f"the dataset has actions {sorted(set(actions) - local.keys())} outside agent "
                            f"{emb.name!r}'s action space")
        labels = torch.tensor([local[a] for a in actions], device=gen.device)
        return F.cross_entropy(action_logits(model, batch, gen.device), labels)

    def batches(start_step):
        return resumable_batches(lambda epoch: training.loader(config.batch_size, [config.seed, epoch], window=2,
                                                               every_start=True), start_step)

    def validate(model, amp):
        acc, ce = accuracy(model, training.val, training.val_episodes)
        return {"val_loss": ce, "val_accuracy": acc}

    check_model_memory(lambda: IVDNet(ivd_config), "lower --channels or --blocks")
    torch.manual_seed(config.seed)
    run = Run(kind=CHECKPOINT_FORMAT, out=training.out, model=IVDNet(ivd_config), loss=loss, batches=batches,
              validate=validate, desc=f"train ivd {emb.name}", meta={
                  **training.meta, "agent": emb.name,
                  "ivd_config": json.dumps(ivd_config.to_dict()), "train_config": json.dumps(config.to_dict())})
    return run, training.state


def train_ivds(config: IVDTrainConfig, resume: bool = False, progress: bool = True) -> dict[str, Path]:
    """``--agent all``: one IVD per agent present in the data, in ``OUT/<agent>/``; else one IVD in ``OUT``."""
    with datasets_opened_once():  # every agent's run reads the same datasets: opened and checked once
        return _train_ivds(config, resume, progress)


def _train_ivds(config: IVDTrainConfig, resume: bool, progress: bool) -> dict[str, Path]:
    data = open_training_dataset(config.data)  # first: it registers the agents it holds, which --agent may name
    if config.agent == UNIVERSAL:
        return {UNIVERSAL: train_ivd(config, UNIVERSAL, resume, progress)}
    if config.agent != "all":
        return {get_embodiment(config.agent).name: train_ivd(config, config.agent, resume, progress)}
    runs, agents = {}, sorted(set(data.agents.tolist()))
    for agent_id in agents:  # every agent's directory can be written: checked before the first trains
        check_output(Path(config.out) / get_embodiment(agent_id).name, directory=True)
    created = not Path(config.out).exists()
    try:
        for k, agent_id in enumerate(agents):
            name = get_embodiment(agent_id).name
            once = config.verify and k == 0  # the same datasets for every agent: their checksums are checked once
            runs[name] = train_ivd(replace(config, out=str(Path(config.out) / name), verify=once), agent_id, resume,
                                   progress)
    except BaseException:
        if created and Path(config.out).is_dir() and not any(Path(config.out).iterdir()):
            Path(config.out).rmdir()  # a run that failed before its first agent's checkpoint leaves nothing
        raise
    return runs
