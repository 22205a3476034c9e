"""Figure 1 (agent conditioning) and success against NFE.

Figure 1: success with a single-agent planner trained on an agent's small
dataset (N episodes) and on its large one (6N, the pooled size, as in the
paper), and with pooled planners (the training agents' N each) conditioned on
nothing, the agent id, the action space, or example trajectories. Each bar is
shown for the standard agent (the paper's panel) and as the mean over the
training agents (a single-agent planner for each of them), or over the run
scale's ``figure1_agents`` (the quick maze: the standard agent alone, as the
paper's figure). It runs at every N
of the run scale's ``figure1_grid`` (none: the data's own size; quick 8x8: the
N the transfer study chooses on validation layouts, and 5,000); below the
full size the data is each agent's first N episodes (:meth:`Builder.scarce`)
and the planners stop at a validation plateau (:data:`ucap.experiments.graph.SCARCE_PLANNER`),
as in the transfer study, whose stages they share. Every bar of a panel labels
with the same IVDs, each agent's on its first N episodes (what the agent has),
so the bars differ by their planner alone; a planner is distilled, and its
dynamics learned, on its own training data (6N for the large single-agent one).
"""

from __future__ import annotations

import csv
import math
import textwrap
from pathlib import Path

import numpy as np

from ucap.core.errors import UcapError
from ucap.experiments.graph import Builder
from ucap.experiments.presets import SHORTFALL

BARS = ["single-agent small", "single-agent large", "pooled, no conditioning", "pooled, agent id",
        "pooled, action space", "pooled, example trajectory"]
#: The pooled bars and the conditioning each one's planner has.
POOLED = {"pooled, no conditioning": "none", "pooled, agent id": "agent-id", "pooled, action space": "action-space",
          "pooled, example trajectory": "example"}


def figure1_grid(builder: Builder, shortfall: int | None = None) -> list[int]:
    """The N of Figure 1: the run scale's ``figure1_grid``, or the data's own size. Its :data:`SHORTFALL` entry
    is ``shortfall`` (the transfer study's choice), left out while that is None."""
    from ucap.data.presets import preset_sizes

    grid = builder.preset.figure1_grid or (preset_sizes(builder.preset.data, builder.level).small,)
    return sorted({shortfall if n == SHORTFALL else n for n in grid if n != SHORTFALL or shortfall is not None})


def _single_agent(builder: Builder, seed: int, agent: str, n: int, large: bool):
    """The agent's planner on its first ``n`` episodes, or (``large``) on as many as the pool has (6N: at the
    full size the data stage's ``<agent>-large``)."""
    from ucap.data.presets import preset_sizes

    size = n * len(builder.train_agents) if large else n
    if size > preset_sizes(builder.preset.data, builder.level).small:  # only the full size's large set is bigger
        return builder.planner(seed, f"{agent}-large", f"{agent}-val", "none")
    return builder.scarce(size).planner(seed, f"{agent}-train", f"{agent}-val", "none")


def figure1_bars(builder: Builder) -> list[str]:
    """The bars the run scale's planners can have: example conditioning reads whole-grid example frames, which a
    planner with a planning window (the maze's) cannot, so there that bar is left out, as the paper left out
    maze variants that did not fit."""
    windowed = bool(builder.preset.planner.get("window"))
    return [bar for bar in BARS if not (windowed and POOLED.get(bar) == "example")]


def figure1_agents(builder: Builder) -> list[str]:
    """The agents of Figure 1: the run scale's ``figure1_agents``, or every training agent."""
    agents = list(builder.preset.figure1_agents) or builder.train_agents
    unknown = [a for a in agents if a not in builder.train_agents]
    if unknown:
        raise UcapError(f"figure1_agents {', '.join(unknown)} are not training agents "
                        f"({', '.join(builder.train_agents)})")
    return agents


def figure1_stages(builder: Builder, seeds: int, shortfall: int | None = None) -> dict:
    """``{n: {bar: [per seed: {agent: evaluation stage}]}}`` over :func:`figure1_agents` (the standard one among
    them) and :func:`figure1_grid`; a pooled planner's evaluation on all of them is one stage."""
    agents, plan = figure1_agents(builder), {}
    for n in figure1_grid(builder, shortfall):
        scarce = builder.scarce(n)
        bars = {bar: [] for bar in figure1_bars(builder)}
        for seed in range(seeds):
            for bar, large in (("single-agent small", False), ("single-agent large", True)):  # the panel's IVDs
                bars[bar].append({a: scarce.evaluate(_single_agent(builder, seed, a, n, large), [a]) for a in agents})
            for bar, conditioning in ((b, c) for b, c in POOLED.items() if b in bars):
                model = scarce.planner(seed, conditioning=conditioning)
                evaluation = scarce.evaluate(model, agents, examples=conditioning == "example")
                bars[bar].append(dict.fromkeys(agents, evaluation))
        plan[n] = bars
    return plan


def figure1_targets(plan: dict) -> list:
    return list({s.key: s for bars in plan.values() for runs in bars.values() for run in runs
                 for s in run.values()}.values())


def mean_se(values: list[float]) -> tuple[float, float | None]:
    """Mean and standard error over seeds (none with one seed)."""
    se = float(np.std(values, ddof=1) / math.sqrt(len(values))) if len(values) > 1 else None
    return float(np.mean(values)), se


def sampling_se(successes: list[float], episodes: int) -> float:
    """The standard error that the test episodes alone give a mean over agents (each agent's success a binomial
    share of ``episodes``): with one seed, the only noise a row can state."""
    return math.sqrt(sum(p * (1 - p) for p in successes) / episodes) / len(successes)


def error_bars(errors: list[float | None]) -> list[float] | None:
    """Standard errors to draw, or None (no bars) where they are missing: with one seed there are none, and a
    zero-width bar would claim a certainty nobody measured."""
    return None if any(e is None for e in errors) else errors


def summarize_figure1(plan: dict, root: Path) -> list[dict]:
    """One row per N and bar: the standard agent's success and the mean over the figure's agents, each the
    mean (and standard error) over seeds, and the standard error the test episodes alone give it
    (:func:`sampling_se`: with one seed, the only noise a bar can state)."""
    rows = []
    for n, bars in plan.items():
        for bar, runs in bars.items():
            per_seed = [{a: s.result(root)[a] for a, s in run.items()} for run in runs]
            standard = mean_se([r["standard"] for r in per_seed])
            mean = mean_se([float(np.mean(list(r.values()))) for r in per_seed])
            episodes = len(runs) * runs[0]["standard"].config["episodes"]  # test episodes per agent, over the seeds
            agents = {a: float(np.mean([r[a] for r in per_seed])) for a in per_seed[0]}
            rows.append({"episodes_per_agent": n, "planner": bar, "standard_success": standard[0],
                         "standard_stderr": standard[1], "standard_sampling_se": sampling_se([standard[0]], episodes),
                         "mean_success": mean[0], "mean_stderr": mean[1],
                         "mean_sampling_se": sampling_se(list(agents.values()), episodes),
                         "seeds": len(runs), "agents": len(per_seed[0])})
    return rows


def write_figure1(rows: list[dict], out: Path, title: str) -> list[Path]:
    """``figure1.csv`` and ``figure1.png``: one panel per N and view (the standard agent, and the mean over the
    figure's agents when there are several), value labels on the bars, error bars only with 2 or more seeds."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    fields = ["episodes_per_agent", "planner", "standard_success", "standard_stderr", "standard_sampling_se",
              "mean_success", "mean_stderr", "mean_sampling_se", "seeds", "agents"]
    with open(out / "figure1.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        writer.writerows({k: (f"{v:.4f}" if isinstance(v, float) else "" if v is None else v) for k, v in r.items()}
                         for r in rows)
    grid = sorted({r["episodes_per_agent"] for r in rows})
    views = [("standard", "the standard agent")]
    if rows[0]["agents"] > 1:
        views.append(("mean", f"mean over {rows[0]['agents']} training agents"))
    fig, axes = plt.subplots(len(grid), len(views), figsize=(5.5 * len(views), 3.6 * len(grid)), squeeze=False)
    colours = ["#999999", "#666666", "#9ecae1", "#6baed6", "#2171b5", "#08519c"]
    for axes_row, n in zip(axes, grid):
        points = [r for r in rows if r["episodes_per_agent"] == n]
        for ax, (view, label) in zip(axes_row, views):
            means = [p[f"{view}_success"] for p in points]
            bars = ax.bar(range(len(points)), means, yerr=error_bars([p[f"{view}_stderr"] for p in points]),
                          capsize=4, color=colours[:len(points)])
            ax.bar_label(bars, labels=[f"{m:.3f}" for m in means], fontsize=7)
            ax.set_xticks(range(len(points)), ["\n".join(textwrap.wrap(p["planner"], 13)) for p in points], fontsize=7)
            ax.set_ylim(0, 1.08)
            ax.set_ylabel("test success")
            ax.set_title(f"N = {n:,} episodes per agent: {label}", fontsize=9)
    fig.suptitle(textwrap.fill(title, 55 * len(views)), fontsize=9)  # (a line as wide as the figure)
    fig.tight_layout()
    fig.savefig(out / "figure1.png", dpi=120)
    plt.close(fig)
    return [out / "figure1.png", out / "figure1.csv"]


# --- success against network evaluations --------------------------------------------------------

SAMPLERS = ("heun", "dpmpp_2m", "euler")


def nfe_stages(builder: Builder, seeds: int, agents: list[str]) -> dict:
    """``{sampler: {nfe: [eval stage per seed]}}`` for the pooled action-space planner."""
    from ucap.models.planner.edm import nfe as nfe_of
    from ucap.models.planner.edm import steps_for_nfe

    plan = {}
    for sampler in SAMPLERS:
        grid = sorted({nfe_of(sampler, steps_for_nfe(sampler, n)) for n in builder.preset.nfe_grid})
        plan[sampler] = {n: [builder.evaluate(builder.planner(seed), agents, sampler=sampler, nfe=n)
                             for seed in range(seeds)] for n in grid}
    return plan


def write_nfe(plan: dict, root: Path, out: Path, title: str) -> list[Path]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(6, 4))
    with open(out / "nfe.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["sampler", "nfe", "success", "stderr", "seeds"])
        for sampler, by_nfe in plan.items():
            points = []
            for n, stages in sorted(by_nfe.items()):
                mean, se = mean_se([float(np.mean(list(s.result(root).values()))) for s in stages])
                writer.writerow([sampler, n, f"{mean:.4f}", "" if se is None else f"{se:.4f}", len(stages)])
                points.append((n, mean, se))
            xs, ys, es = zip(*points)
            ax.errorbar(xs, ys, yerr=error_bars(list(es)), marker="o", capsize=3, label=sampler)
    ax.set_xscale("log")
    ax.set_ylim(0, 1)
    ax.set_xlabel("network evaluations per plan")
    ax.set_ylabel("success rate")
    ax.set_title(textwrap.fill(title, 70), fontsize=9)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "nfe.png", dpi=120)
    plt.close(fig)
    return [out / "nfe.png", out / "nfe.csv"]
