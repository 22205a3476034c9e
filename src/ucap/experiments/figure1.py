"""Figure 1 (agent conditioning), the positive-transfer result, and success against NFE.

Figure 1: the standard agent's success with a single-agent planner trained on
its small and on its large dataset, and with pooled planners (agents 0-5)
conditioned on nothing, the agent id, the action space, or example
trajectories. Positive transfer: single-agent planners on each agent's small
data, averaged over agents 0-5, against the pooled action-space planner.
"""

from __future__ import annotations

import csv
import math
import textwrap
from pathlib import Path

import numpy as np

from ucap.experiments.graph import Builder

BARS = ["single-agent small", "single-agent large", "pooled, no conditioning", "pooled, agent id",
        "pooled, action space", "pooled, example trajectory"]
#: The paper's positive-transfer numbers (the paper): small single-agent planners vs UCAP.
PAPER_TRANSFER = {"single-agent small planners (agents 0-5)": 0.672, "pooled action-space planner (UCAP)": 0.892}


def figure1_stages(builder: Builder, seeds: int) -> dict:
    plan = {bar: [] for bar in BARS}
    for seed in range(seeds):
        models = {
            "single-agent small": builder.planner(seed, "standard-train", "standard-val", "none"),
            "single-agent large": builder.planner(seed, "standard-large", "standard-val", "none"),
            "pooled, no conditioning": builder.planner(seed, conditioning="none"),
            "pooled, agent id": builder.planner(seed, conditioning="agent-id"),
            "pooled, action space": builder.planner(seed),
            "pooled, example trajectory": builder.planner(seed, conditioning="example"),
        }
        for bar, model in models.items():
            plan[bar].append(builder.evaluate(model, ["standard"], examples=bar.endswith("trajectory")))
    return plan


def transfer_stages(builder: Builder, seeds: int) -> dict:
    agents = builder.train_agents
    single = [[builder.evaluate(builder.planner(seed, f"{a}-train", f"{a}-val", "none"), [a]) for a in agents]
              for seed in range(seeds)]
    pooled = [[builder.evaluate(builder.planner(seed), agents)] for seed in range(seeds)]
    names = list(PAPER_TRANSFER)
    return {names[0]: single, names[1]: pooled}


def _mean_se(values: list[float]) -> tuple[float, float | None]:
    se = float(np.std(values, ddof=1) / math.sqrt(len(values))) if len(values) > 1 else None
    return float(np.mean(values)), se


def error_bars(errors: list[float | None]) -> list[float] | None:
    """Standard errors to draw, or None (no bars) where they are missing: with one seed there are none, and a
    zero-width bar would claim a certainty nobody measured."""
    return None if any(e is None for e in errors) else errors


def write_figure1(plan: dict, transfer: dict, root: Path, out: Path, title: str) -> list[Path]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    bars = {bar: _mean_se([s.result(root)["standard"] for s in stages]) for bar, stages in plan.items()}
    with open(out / "figure1.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["planner", "standard_success", "stderr", "seeds"])
        for bar, (mean, se) in bars.items():
            writer.writerow([bar, f"{mean:.4f}", "" if se is None else f"{se:.4f}", len(plan[bar])])
    fig, ax = plt.subplots(figsize=(8, 4))
    means = [m for m, _ in bars.values()]
    ax.bar(range(len(bars)), means, yerr=error_bars([se for _, se in bars.values()]), capsize=4,
           color=["#999999", "#666666", "#9ecae1", "#6baed6", "#2171b5", "#08519c"])
    ax.set_xticks(range(len(bars)), [b.replace(", ", ",\n") for b in bars], fontsize=8)
    ax.set_ylim(0, 1)
    ax.set_ylabel("success rate, standard agent")
    ax.set_title(textwrap.fill(title, 90), fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "figure1.png", dpi=120)
    plt.close(fig)
    rows = []
    for name, runs in transfer.items():
        values = [float(np.mean([np.mean(list(s.result(root).values())) for s in run])) for run in runs]
        mean, se = _mean_se(values)
        rows.append([name, f"{mean:.4f}", "" if se is None else f"{se:.4f}", PAPER_TRANSFER[name]])
    with open(out / "transfer.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["planners", "mean_success_agents_0_5", "stderr", "paper"])
        writer.writerows(rows)
    return [out / "figure1.png", out / "figure1.csv", out / "transfer.csv"]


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
                mean, se = _mean_se([float(np.mean(list(s.result(root).values()))) for s in stages])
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
