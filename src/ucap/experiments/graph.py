"""The stages of the paper's experiments, built from a preset.

The same recipe gives the same stage (same key) whichever pipeline asks for
it, so ``table1``, ``figure1`` and ``nfe`` run in one ``--out`` share their
datasets, IVDs and planners.
"""

from __future__ import annotations

import copy
from dataclasses import replace
from functools import cached_property

from ucap.act.methods import InferenceConfig
from ucap.core.embodiments import IN_DISTRIBUTION, OUT_OF_DISTRIBUTION, get_embodiment, parse_agents
from ucap.core.errors import UcapError
from ucap.experiments.presets import ReproducePreset
from ucap.experiments.stages import Stage, recipe

#: Episodes of its own that the learned dynamics takes from an agent with a primitive no training agent has
#: (enough for every heading of reverser's turn_around: docs/dynamics.md).
NEW_PRIMITIVE_EPISODES = 10
ID_AGENTS = [get_embodiment(a).name for a in IN_DISTRIBUTION]
OOD_AGENTS = [get_embodiment(a).name for a in OUT_OF_DISTRIBUTION]
#: A planner's early stop on data :meth:`Builder.scarce` cut: validations every this many steps, and the
#: patience (small data does not pay for the cap's steps it cannot use).
SCARCE_PLANNER = {"val_every": 500, "ckpt_every": 500, "patience": 3}


def min_actions() -> int:
    """Actions every generated episode has at least (the generator's ``min_length``): what a batch of
    transitions from N episodes can surely hold is N times this."""
    from ucap.core.options import default_of
    from ucap.data.generate import GenerationConfig

    return max(1, default_of(GenerationConfig, "min_length"))


class Builder:
    """Stage factory for one level, preset and split of the agents (names, ids or definitions; default:
    the paper's): ``train_agents`` make the pooled data, ``heldout_agents`` are the unseen ones. Every stage
    reads the datasets of one ``data`` stage (generated with all cores: everything else waits for it). Every
    network stage runs on ``device`` (``--device`` of ``ucap reproduce``), which is not part of any key."""

    def __init__(self, level: str, preset: ReproducePreset, device: str = "auto", train_agents=ID_AGENTS,
                 heldout_agents=OOD_AGENTS):
        self.level, self.preset, self.device = level, preset, device
        self.train_agents = [e.name for e in parse_agents(train_agents)]
        self.heldout_agents = [e.name for e in parse_agents(heldout_agents)]
        both = sorted(set(self.train_agents) & set(self.heldout_agents))
        if both:
            raise UcapError(f"{', '.join(both)}: an agent is either a training or a held-out agent, not both")
        self.data = Stage("data", {"preset": preset.data, "level": level, "seed": 0, "train_agents": self.train_agents,
                                   "heldout_agents": self.heldout_agents}, label=f"data ({preset.data})")

    def scarce(self, n: int) -> "Builder":
        """This builder with each training agent's data cut to its first ``n`` episodes (``<agent>-train`` and
        ``pooled-train``; validation sets and examples unchanged): every model it builds trains on ``n``
        episodes per agent. At the preset's own size that is the data stage itself."""
        from ucap.data.presets import preset_sizes

        if n > preset_sizes(self.preset.data, self.level).small:
            raise UcapError(f"{n} episodes per agent is more than the {self.preset.data} data's "
                            f"{preset_sizes(self.preset.data, self.level).small}")
        if n == preset_sizes(self.preset.data, self.level).small:
            return self
        inputs = {"data": self.data, **{f"episodes:{a}": self.episodes(a, n) for a in self.train_agents}}
        view = Stage("subset", {"level": self.level, "agents": self.train_agents, "episodes": n,
                                "seed": self.data.config["seed"]}, inputs,
                     label=f"data: the first {n} episodes of each training agent")
        scarce = copy.copy(self)
        scarce.data, scarce.per_agent = view, n
        return scarce

    #: Training episodes per agent where :meth:`scarce` cut them (None: the data stage's).
    per_agent: int | None = None

    def _fitted(self, kind: str, fields: dict, dataset: str) -> dict:
        """``fields`` as a model on data :meth:`scarce` made small trains: the batch cut to what ``dataset``
        surely fills (a planner batch takes one window per episode, at each of its noise draws, an IL or IVD
        batch one transition), and a planner stopping at a plateau (:data:`SCARCE_PLANNER`, over the preset's).
        Elsewhere ``fields`` as they are (the stage every pipeline shares)."""
        if self.per_agent is None:
            return fields
        from ucap.core.options import default_of
        from ucap.train.il import ILTrainConfig
        from ucap.train.ivd import IVDTrainConfig
        from ucap.train.planner import TrainConfig

        episodes = self.per_agent * (len(self.train_agents) if dataset.startswith("pooled") else 1)
        capacity = episodes * (fields.get("noise_draws", 1) if kind == "planner" else min_actions())
        config = {"planner": TrainConfig, "il": ILTrainConfig, "ivd": IVDTrainConfig}[kind]
        batch = fields.get("batch_size", default_of(config, "batch_size"))
        fitted = {**fields, **(SCARCE_PLANNER if kind == "planner" else {})}
        return {**fitted, "batch_size": capacity} if capacity < batch else fitted

    def _cut(self) -> str:
        """What a label says of data :meth:`scarce` cut."""
        return "" if self.per_agent is None else f" (first {self.per_agent} episodes per agent)"

    def _train(self, fields: dict, seed: int) -> dict:
        return {**fields, "seed": seed}

    def ivd(self, agent: str, **settings) -> Stage:
        """One IVD per agent, shared by every seed; ``settings`` are IVDTrainConfig fields over the preset's."""
        train = self._train(self._fitted("ivd", {**self.preset.ivd, **settings}, f"{agent}-train"), 0)
        return Stage("ivd", {"level": self.level, "agent": agent, "train": train,
                             "device": self.device}, {"data": self.data}, label=f"ivd {agent}{self._cut()}")

    def universal_ivd(self) -> Stage:
        """One IVD for every agent (masked to each one's actions), trained on the training agents' pooled data:
        a new agent needs no data of its own."""
        return Stage("ivd", {"level": self.level, "agent": "universal", "dataset": "pooled-train", "val": "pooled-val",
                             "train": self._train(self.preset.ivd, 0), "device": self.device}, {"data": self.data},
                     label="ivd universal")

    def planner(self, seed: int, dataset: str = "pooled-train", val: str = "pooled-val",
                conditioning: str = "action-space", **settings) -> Stage:
        """A planner; where the preset warm-starts this level's planners from another level's, that
        level's planner of the same dataset, conditioning and seed is one of its inputs. ``settings`` are
        TrainConfig fields over the preset's (a pipeline's own budget); the warm start has the preset's."""
        train = self._train(self._fitted("planner", {**self.preset.planner, "conditioning": conditioning, **settings},
                                         dataset), seed)
        inputs = {"data": self.data}
        if self.preset.warm_start:
            inputs["warm_start"] = self.warm_start_source.planner(seed, dataset, val, conditioning)
        return Stage("planner", {"level": self.level, "dataset": dataset, "val": val, "train": train,
                                 "device": self.device},
                     inputs, label=f"planner {conditioning} on {dataset}{self._cut()} (seed {seed})")

    def distilled(self, planner: Stage) -> Stage:
        """``planner`` (trained, or finetuned on one agent) distilled into one network evaluation on the data it
        was trained on, with the preset's ``distill`` budget (:func:`ucap.train.planner.train_planner`'s
        ``distill``): a finetuned planner on its mix of the agent's episodes and the replayed pool."""
        source = planner
        while source.kind != "planner":  # a finetuned planner: the pooled planner it started from
            source = source.inputs["model"]
        words = {k: v for k, v in source.config["train"].items() if k == "encoder"}  # the teacher's instructions
        words.update(self._teacher_nfe())
        if planner is source:
            dataset = {"dataset": planner.config["dataset"], "val": planner.config["val"]}
            train = self._fitted("planner", {**words, **self.preset.distill}, dataset["dataset"])
        else:
            dataset, train = {"agent": planner.config["agent"]}, {**words, **self.preset.distill}
        examples = {"examples": True} if source.config["train"].get("conditioning") == "example" else {}
        data = source.inputs["data"] if planner is source else self.data  # a planner's own data, at its own size
        return Stage("distill", {"level": self.level, **dataset, **examples, "train": self._train(train, 0),
                                 "device": self.device},
                     {"model": planner, "data": data}, label=f"distil {planner.label}")

    def _teacher_nfe(self) -> dict:
        """The teacher samples as the pipeline would evaluate it undistilled: the level's NFE (20 in the maze),
        set only where it differs from the trainer's default (so the 8x8 stages' keys stay as they were)."""
        from ucap.core.options import default_of
        from ucap.train.planner import TrainConfig

        nfe = self.preset.inference.nfe
        return {"distill_nfe": nfe} if nfe and nfe != default_of(TrainConfig, "distill_nfe") else {}

    @cached_property
    def warm_start_source(self) -> "Builder":
        """The builder of the level this level's planners warm-start from (the same agents and device)."""
        return Builder(self.preset.warm_start, self.preset.warm_start_preset, self.device, self.train_agents,
                       self.heldout_agents)

    def il(self, seed: int, variant: str, dataset: str = "pooled-train", val: str = "pooled-val",
           agent: str | None = None, **settings) -> Stage:
        """An IL policy; ``settings`` are ILTrainConfig fields over the preset's (a row's own design)."""
        train = self._train(self._fitted("il", {**self.preset.il, "variant": variant, "agent": agent, **settings},
                                         dataset), seed)
        return Stage("il", {"level": self.level, "dataset": dataset, "val": val, "train": train,
                            "device": self.device},
                     {"data": self.data}, label=f"il-{variant} on {dataset}{self._cut()} (seed {seed})")

    def finetune_steps(self, model: Stage) -> int:
        """The preset's finetuning budget for the pooled ``model``, in its own batches."""
        return self.preset.finetune_steps_for(recipe(model.kind, model.config, model.inputs)["batch_size"])

    def finetune(self, model: Stage, kind: str, agent: str) -> Stage:
        return Stage("finetune", {"level": self.level, "model": kind, "agent": agent,
                                  "steps": self.finetune_steps(model), "device": self.device},
                     {"model": model, "data": self.data}, label=f"finetune {model.label} on {agent}")

    def episodes(self, agent: str, n: int) -> Stage:
        """The agent's first ``n`` training episodes (the data stage's seed, so a prefix of ``<agent>-train``)."""
        return Stage("fewshot-data", {"level": self.level, "agent": agent, "episodes": n,
                                      "seed": self.data.config["seed"]}, label=f"first {n} episodes of {agent}")

    def dynamics(self, agents: list[str], dataset: str = "pooled-train", data: Stage | None = None) -> Stage:
        """The learned dynamics for evaluating ``agents``: the transitions of ``dataset`` of ``data`` (the
        planner's own training data; the builder's data stage by default), plus the first
        :data:`NEW_PRIMITIVE_EPISODES` episodes of each of ``agents`` with a primitive none of the training
        agents has; validated on every agent's ``-val`` set."""
        known = {a for t in self.train_agents for a in get_embodiment(t).actions}
        new = sorted(a for a in agents if not set(get_embodiment(a).actions) <= known)
        inputs = {"data": data or self.data, **{f"episodes:{a}": self.episodes(a, NEW_PRIMITIVE_EPISODES) for a in new}}
        return Stage("dynamics", {"level": self.level, "dataset": dataset,
                                  "val": [f"{a}-val" for a in [*self.train_agents, *self.heldout_agents]],
                                  "new_agent_episodes": NEW_PRIMITIVE_EPISODES},
                     inputs, label=f"dynamics on {dataset}" + (f" (+ {', '.join(new)})" if new else ""))

    def evaluate(self, model: Stage, agents: list[str], sampler: str | None = None, nfe: int | None = None,
                 examples: bool = False, checkpoint: str | None = None, split: str = "test",
                 episodes: int | None = None, ivd: str = "own", **inference) -> Stage:
        """Evaluate ``model`` (its ``best.pt``, or the run's file ``checkpoint``: a snapshot) on ``agents``
        on ``split`` layouts; a planner plans with the preset's inference, ``sampler`` and ``nfe`` or
        other InferenceConfig fields (``inference``) replaced, and labels with each agent's ``own`` IVD,
        the ``universal`` one, or the learned ``dynamics`` (:mod:`ucap.act.label`, the universal IVD where it
        knows no action). Where the preset distils (``distill``), a trained planner evaluated with the
        preset's inference is its :meth:`distilled` one, planning in one network evaluation."""
        asked_nfe = sampler or nfe is not None or {"sampler", "nfe"} & set(inference)  # the NFE study
        trained = model.kind == "planner" or model.config.get("model") == "planner"  # or finetuned
        if trained and self.preset.distill and checkpoint is None and not asked_nfe:
            model, nfe, sampler = self.distilled(model), 1, self.preset.inference.sampler
        ucap = model.kind in ("planner", "distill") or model.config.get("model") == "planner"
        if ivd == "dynamics":  # the learned dynamics label the transitions, the universal IVD what it does not know
            inference = {**inference, "label": "dynamics"}
        config = {"level": self.level, "agents": agents, "episodes": episodes or self.preset.episodes,
                  "method": "ucap" if ucap else "il", "device": self.device, "split": split,
                  "checkpoint": checkpoint}
        inputs = {"model": model}
        if ucap:
            changes = {**inference, **({"sampler": sampler, "nfe": nfe} if sampler else {})}
            settings = replace(self.preset.inference, **changes).to_dict()
            del settings["device"]  # the stage's own device says where it runs
            config.update(inference=settings, examples=examples)
            ivds = {"ivd:universal": self.universal_ivd()} if ivd in ("universal", "dynamics") else {
                f"ivd:{a}": self.ivd(a) for a in agents}
            inputs.update(ivds, data=self.data)
            if settings["dynamics"] == "learned" and InferenceConfig(**settings).asks_dynamics():
                # learned from the planner's own training data (a finetuned planner's: the pool it started from)
                trained_on = model.inputs["model"] if model.kind == "distill" else model
                data = trained_on.inputs["data"] if trained_on.kind == "planner" else None
                inputs["dynamics"] = self.dynamics(agents, model.config.get("dataset", "pooled-train"), data)
        at = f" at {checkpoint}" if checkpoint else ""
        at += {"universal": " with the universal IVD", "dynamics": " labelled by the learned dynamics"}.get(
            ivd, "") if ucap else ""
        at += " with true dynamics" if ucap and config["inference"]["dynamics"] == "true" else ""
        return Stage("evaluate", config, inputs, label=f"evaluate {model.label}{at} on {', '.join(agents)} ({split})")

    def grounded_path(self, planner: Stage, agents: list[str], split: str = "test") -> Stage:
        """The oracle ceiling: shortest paths on the true dynamics to the cell ``planner``'s grounding picks."""
        config = {"level": self.level, "agents": agents, "episodes": self.preset.episodes, "method": "grounded-path",
                  "device": self.device, "split": split, "checkpoint": None}
        return Stage("evaluate", config, {"model": planner},
                     label=f"evaluate grounded shortest paths of {planner.label} on {', '.join(agents)} ({split})")

    def learned_path(self, planner: Stage, agents: list[str], split: str = "test") -> Stage:
        """The fully learned ceiling: shortest paths on the *learned* dynamics (those UCAP's own evaluation
        of ``planner`` snaps with) to the cell ``planner``'s grounding picks; no plans, no IVD."""
        config = {"level": self.level, "agents": agents, "episodes": self.preset.episodes, "method": "learned-path",
                  "device": self.device, "split": split, "checkpoint": None}
        dynamics = self.dynamics(agents, planner.config.get("dataset", "pooled-train"), planner.inputs["data"])
        return Stage("evaluate", config, {"model": planner, "dynamics": dynamics},
                     label=f"evaluate learned-dynamics shortest paths of {planner.label} on {', '.join(agents)} "
                           f"({split})")
