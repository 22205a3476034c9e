"""``ucap reproduce table1|figure1|nfe|fewshot|zeroshot|transfer`` (one or several): build the stage graph, run what is
missing, write the outputs."""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

from ucap.core.errors import UcapError
from ucap.core.options import option
from ucap.core.runtime import DEVICE_HELP
from ucap.experiments.executor import make_executor, run_pipeline
from ucap.experiments.fewshot import fewshot_stages, fewshot_targets, fewshot_title, write_fewshot
from ucap.experiments.fewshot import summarize as summarize_fewshot
from ucap.experiments.figure1 import figure1_stages, figure1_targets, nfe_stages, summarize_figure1, write_figure1, write_nfe
from ucap.experiments.graph import ID_AGENTS, OOD_AGENTS, Builder
from ucap.experiments.presets import SHORTFALL, get_preset
from ucap.experiments.stages import Stage, check_results_dir, claim_results_dir
from ucap.experiments.table1 import (
    all_stages,
    curve_points,
    curve_stages,
    summarize,
    table1_stages,
    write_curves,
    write_table,
)
from ucap.world.envs import get_level


def check_preset(scale) -> None:
    """Build every config a run scale describes, so a wrong field or value fails before any stage runs."""
    from dataclasses import fields

    from ucap.core.options import validate
    from ucap.train.il import ILTrainConfig
    from ucap.train.ivd import IVDTrainConfig
    from ucap.train.planner import TrainConfig, apply_preset

    for name, config_class in (("planner", TrainConfig), ("ivd", IVDTrainConfig), ("il", ILTrainConfig)):
        values = getattr(scale, name)
        unknown = set(values) - {f.name for f in fields(config_class)}
        if unknown:
            raise UcapError(f"the preset's {name} settings have unknown fields: {', '.join(sorted(unknown))}")
        config = config_class(data="", out="", **values)
        validate(apply_preset(config, set(values)) if config_class is TrainConfig else config)


PIPELINES = ("table1", "figure1", "nfe", "fewshot", "zeroshot", "transfer", "agents")


@dataclass(frozen=True)
class ReproduceOptions:
    """How a reproduction runs (``ucap reproduce``'s options; the keyword arguments of :func:`reproduce`)."""

    seeds: int | None = option(None, "training seeds", minimum=1, maximum=64)
    workers: int | None = option(None, "local worker processes for independent stages, each with cores/workers "
                                       "torch threads", minimum=1, maximum=512)
    ray: str | None = option(None, "run stages on a Ray cluster instead ('auto', 'ray://host:10001', or 'local'); "
                                   "needs pip install 'ucap[ray]' and a file system every node sees",
                             metavar="ADDRESS")
    device: str = option("auto", DEVICE_HELP)
    episodes: int | None = option(None, "test episodes per agent", minimum=1, maximum=100_000)
    train_agents: str | None = option(None, "the agents of the pooled training data, as --agent names them")
    heldout_agents: str | None = option(None, "the unseen agents, as --agent names them")
    transfer_n: tuple[int, ...] | None = option(None, "the transfer study's N (episodes per training agent), a comma "
                                                      "list that replaces the preset's grid, e.g. with an N added "
                                                      "where a curve crosses 0.99 (BabyAI's sample efficiency); the "
                                                      "N already done are reused", minimum=1, metavar="N,N,...")
    write_only: bool = option(False, "run nothing: write the results of the stages already done in --out (while "
                                     "another process runs the pipeline, or from imported records); a pipeline "
                                     "with results still to run is skipped, except transfer, which writes its "
                                     "finished N")

    #: What each None above stands for, as ``--help`` shows it.
    DEFAULTS = {"seeds": "the preset's", "workers": f"all cores, {os.cpu_count() or 1} here", "ray": "none",
                "episodes": "the preset's", "train_agents": "the paper's, 0-5", "heldout_agents": "the paper's, 6-7",
                "transfer_n": f"the preset's, quick {','.join(map(str, get_preset('quick').transfer_grid))}"}


def reproduce(what, level: str, preset: str, out: str | Path, seeds: int | None = None,
              workers: int | None = None, ray: str | None = None, device: str = "auto", episodes: int | None = None,
              overrides: dict | None = None, train_agents=None, heldout_agents=None, transfer_n=None,
              write_only: bool = False, report=print) -> list[Path]:
    """Run one pipeline, or several (a list: one executor over all their stages, each shared stage once),
    into ``out`` (its stages under ``out/stages``); the files they wrote.

    ``overrides`` replaces fields of the preset (e.g. ``{"planner": {...}}``), for
    small test runs and ablations; they change the stage keys they touch.
    ``train_agents`` and ``heldout_agents`` (see :class:`Builder`) default to the paper's split, ``workers``
    to every core. ``transfer_n`` and ``write_only``: see :class:`ReproduceOptions`.
    """
    whats = list(dict.fromkeys([what] if isinstance(what, str) else what))
    unknown = [w for w in whats if w not in PIPELINES]
    if unknown or not whats:
        raise UcapError(f"unknown pipeline {', '.join(unknown) or '(none)'}; choose from {', '.join(PIPELINES)}")
    level = get_level(level).name
    changes = {**(overrides or {}), **({"episodes": episodes} if episodes else {}),
               **({"transfer_grid": tuple(sorted(set(transfer_n)))} if transfer_n else {})}
    scale = get_preset(preset).for_level(level).with_overrides(**changes)
    check_preset(scale)
    if not ray:  # local stages run on this machine's devices: a missing GPU fails before any stage
        from ucap.core.runtime import resolve_device
        resolve_device(device)
    seeds = seeds or scale.seeds
    for flag, agents in (("--train-agents", train_agents), ("--heldout-agents", heldout_agents)):
        if agents is not None and not (agents.strip(", ") if isinstance(agents, str) else list(agents)):
            raise UcapError(f"{flag} names no agent; give agent names or ids, or leave it out for the paper's")
    builder = Builder(level, scale, device=device, train_agents=train_agents or ID_AGENTS,
                      heldout_agents=heldout_agents or OOD_AGENTS)
    if "figure1" in whats and "standard" not in builder.train_agents:
        raise UcapError("figure1 is about the standard agent: keep it in --train-agents")
    out = Path(out)
    check_results_dir(out)
    chosen_later = "figure1" in whats and SHORTFALL in builder.preset.figure1_grid  # an N the transfer study picks
    # known at the start where the transfer study in --out is done: Figure 1's panels then run smallest N first
    known = _shortfall(builder, seeds, out, report, quiet=True) if chosen_later else None
    plans = {w: _plan(w, builder, seeds, shortfall=known) for w in whats}
    owned = [(w, phase) for w in whats for phase in _phases(w, plans[w])]

    def write(w: str) -> list[Path]:
        paths = _write(w, plans[w][0], builder, out, preset, seeds)
        if paths:
            (out / f"{w}-config.json").write_text(json.dumps(
                {"level": level, "preset": preset, "seeds": seeds, "scale": asdict(scale),
                 "train_agents": builder.train_agents, "heldout_agents": builder.heldout_agents}, indent=2,
                default=str))
        return paths

    def written_so_far(i: int) -> None:  # a pipeline of several phases writes what it has after each of them
        w = owned[i][0]
        if sum(owner == w for owner, _ in owned) > 1:
            paths = write(w)
            report(f"  wrote {', '.join(p.name for p in paths)} (the finished phases of {w})")

    def executor():  # one per run_pipeline, which closes it
        return make_executor(ray, workers or os.cpu_count() or 1)

    claim_results_dir(out)
    if not write_only:
        run_pipeline([s for _, targets in plans.values() for s in targets], out, executor(), report=report,
                     phases=[phase for _, phase in owned], on_phase=written_so_far)
    if chosen_later and known is None and (n := _shortfall(builder, seeds, out, report)) is not None:
        plans["figure1"] = _plan("figure1", builder, seeds, shortfall=n)
        if not write_only:
            run_pipeline(plans["figure1"][1], out, executor(), report=report)
    if write_only:
        return [path for w in whats for path in _written_if_done(w, plans[w][1], out, write, report)]
    return [path for w in whats for path in write(w)]


def _shortfall(builder: Builder, seeds: int, out: Path, report, quiet: bool = False) -> int | None:
    """The N at which the transfer study in ``out`` finds single-agent planners furthest below the pooled one on
    validation layouts (Figure 1's :data:`SHORTFALL` panel), or None, with a line (none where ``quiet``), while
    those results are not all done."""
    from ucap.experiments.transfer import VALIDATED, shortfall, summarize, transfer_stages, transfer_targets

    validated = {n: {m: rows[m] for m in VALIDATED} for n, rows in transfer_stages(builder, seeds).items()}
    if not all(s.done(out) for s in transfer_targets(validated)):
        if not quiet:
                report("figure1: its N where single-agent planners fall short is chosen by the transfer study's "
                   "validation results, which are not all done in --out: drawn without it (run `ucap reproduce "
                   "transfer` with the same settings and --out, or both together, to add it)")
        return None
    n = shortfall(summarize(validated, out))
    report(f"figure1: the transfer study finds single-agent planners furthest below the pooled planner on "
           f"validation layouts at N = {n:,}: Figure 1 is drawn there too")
    return n


def _written_if_done(what: str, targets: list[Stage], out: Path, write, report) -> list[Path]:
    """``write(what)`` where its results are done (the transfer study and Figure 1: those of their finished N);
    else a line that says how many are not."""
    missing = sum(not s.done(out) for s in targets)
    if missing and what not in ("transfer", "figure1"):
        report(f"{what}: {missing} of its {len(targets)} results are not done yet; nothing written")
        return []
    paths = write(what)
    if not paths:  # the transfer study or Figure 1 with none of its N finished
        report(f"{what}: none of its N is finished yet ({missing} of its {len(targets)} results are not done); "
               "nothing written")
    return paths


def _plan(what: str, builder: Builder, seeds: int, shortfall: int | None = None) -> tuple[object, list[Stage]]:
    """One pipeline's stages as its writer reads them, and the stages to run (``shortfall``: Figure 1's
    :data:`SHORTFALL` N, none while it is not known)."""
    if what == "table1":
        plan = table1_stages(builder, seeds)
        curves = curve_stages(builder, plan)
        return (plan, curves), all_stages(plan) + [s for runs in curves.values() for run in runs for v in run.values()
                                                   for s in v]
    if what == "figure1":
        plan = figure1_stages(builder, seeds, shortfall)
        return plan, figure1_targets(plan)
    if what == "zeroshot":
        from ucap.experiments.zeroshot import new_agents, zeroshot_stages
        plan = zeroshot_stages(builder, seeds, [a for a in new_agents() if a not in builder.train_agents])
        return plan, [s for stages in plan.values() for s in stages]
    if what == "transfer":
        from ucap.experiments.transfer import transfer_stages as scarce_stages
        from ucap.experiments.transfer import transfer_targets
        plan = scarce_stages(builder, seeds)
        return plan, transfer_targets(plan)
    if what == "agents":
        from ucap.experiments.agents import agents_stages, agents_targets
        plan = agents_stages(builder, seeds)
        return plan, agents_targets(plan)
    if what == "nfe":
        plan = nfe_stages(builder, seeds, builder.train_agents)
        return plan, [s for by_nfe in plan.values() for v in by_nfe.values() for s in v]
    plan = fewshot_stages(builder, seeds)
    return plan, fewshot_targets(plan)


def _phases(what: str, planned: tuple[object, list[Stage]]) -> list[list[Stage]]:
    """The order in which a pipeline's results finish (:func:`run_pipeline`'s ``phases``): the transfer study's
    N and Figure 1's panels from the smallest N up, each N whole before the next; every other pipeline as one
    phase."""
    plan, targets = planned
    if what == "transfer":
        from ucap.experiments.transfer import transfer_targets
        return [transfer_targets({n: rows}) for n, rows in plan.items()]
    if what == "figure1":
        return [figure1_targets({n: bars}) for n, bars in sorted(plan.items())]
    return [targets]


def _write(what: str, plan, builder: Builder, out: Path, preset: str, seeds: int) -> list[Path]:
    """The files of one pipeline whose stages are done."""
    level = builder.level
    if what == "table1":
        plan, curves = plan
        rows = summarize(plan, out)
        split = "" if (builder.train_agents, builder.heldout_agents) == (ID_AGENTS, OOD_AGENTS) else (
            f"; training agents {', '.join(builder.train_agents)}, held out {', '.join(builder.heldout_agents)}")
        title = f"Table 1 ({level}, preset {preset}, {seeds} seed(s){split})"
        curves_title = (f"Learning curves ({scale_text(level, preset, seeds)}, "
                        f"{builder.preset.curve_episodes} validation episodes per agent and snapshot{split})")
        return [*write_table(rows, out, title), *write_curves(curve_points(curves, out), out, curves_title)]
    if what == "zeroshot":
        from ucap.experiments.zeroshot import summarize as summarize_zeroshot
        from ucap.experiments.zeroshot import write_zeroshot
        return list(write_zeroshot(summarize_zeroshot(plan, out), out, f"Zero-shot agents ({level}, preset {preset}, "
                                                                        f"{seeds} seed(s))"))
    if what == "fewshot":
        return write_fewshot(*summarize_fewshot(plan, out), out, fewshot_title(builder, preset, seeds))
    scale = f"{scale_text(level, preset, seeds)}, {builder.preset.episodes} test episodes per agent"
    if what == "transfer":
        from ucap.experiments.transfer import summarize as summarize_transfer
        from ucap.experiments.transfer import transfer_targets, write_transfer
        finished = {n: rows for n, rows in plan.items() if all(s.done(out) for s in transfer_targets({n: rows}))}
        if not finished:
            return []
        return write_transfer(summarize_transfer(finished, out), out, f"Transfer where data is scarce ({scale}): "
                                                                      "success against training episodes per agent",
                              to_run=[n for n in plan if n not in finished])
    if what == "agents":
        from ucap.experiments.agents import summarize as summarize_agents
        from ucap.experiments.agents import write_agents
        return write_agents(summarize_agents(plan, out), out, f"Every method on every agent ({scale})",
                            builder.train_agents)
    if what == "figure1":
        finished = {n: bars for n, bars in plan.items() if all(s.done(out) for s in figure1_targets({n: bars}))}
        if not finished:  # none of its panels done (or its only N is the one the transfer study has not chosen yet)
            return []
        to_run = sorted(n for n in plan if n not in finished)
        title = f"Figure 1 ({scale}): agent conditioning of the planner, single-agent against pooled planners"
        if to_run:
            title += f" (so far: N = {', '.join(f'{n:,}' for n in to_run)} still to run)"
        return write_figure1(summarize_figure1(finished, out), out, title)
    return write_nfe(plan, out, out, f"UCAP success against NFE ({scale}, agents "
                                     f"{', '.join(builder.train_agents)})")


def scale_text(level: str, preset: str, seeds: int) -> str:
    """What a plot's title says of its run: level, scale and seeds."""
    return f"{level}, preset {preset}, {seeds} seed{'s' if seeds > 1 else ''}"
