"""Positive transfer where data is scarce (beyond the paper's one point): ``ucap reproduce transfer``.

The paper's question: does pooling the data of agents with different action
spaces help when each agent has too little of its own? For each N of the run
scale's ``transfer_grid``, every training agent keeps only its first N
training episodes (:meth:`Builder.scarce`: a prefix of ``<agent>-train``, the
pooled set 6N), and every model below trains on them alone:

* **IL-SA**: each agent's own policy on its N episodes;
* **IL-CA-Union**, **IL-CA-AH**: one policy on the pooled 6N;
* **UCAP (action-space)**: the pooled planner, each agent's IVD trained on its
  N episodes, plans snapped with a dynamics model learned from the pool
  (fully learned), and the same with the hand-coded primitive table (a
  reference row: it knows the true dynamics);
* **single-agent planners**: each agent's planner (no conditioning) on its N
  episodes, its IVD, and a dynamics model learned from those N episodes alone
  (the paper's "universal policies trained on the small single-agent
  datasets").

At the data preset's own size (quick: 5,000) these are Table 1's stages
(IL-SA-Small, the pooled models, the IVDs) and Figure 1's single-agent
planners, so a run in the same ``--out`` shares them.

**Budgets**, declared: every model has the run scale's settings. IL trains
to its validation plateau (patience 4) or its cap; below the full size every
planner validates every 500 steps and stops after 3 validations without
improvement (patience 3) or at its cap, so small data does not pay for
8,000 steps it cannot use. A batch is cut to what the data surely fills where
the data is smaller (a planner batch takes one window per episode, an IL or
IVD batch one transition, and an episode has at least ``min_length`` = 4
actions). Validation is the data stage's (500 episodes per agent at quick)
for every N and every model; nothing is tuned on test layouts. The CSV
carries each row's budget per model: CPU-minutes, steps, samples seen and
the step the validation kept.

The two planner rows are also evaluated on validation layouts: where
single-agent planners fall furthest below the pooled one there
(:func:`shortfall`) is the N at which Figure 1 is worth drawing, chosen
without looking at a test layout.

Outputs: ``transfer.csv`` (method x N: mean success over the training agents,
standard error over seeds, each agent's success and the budget),
``transfer.md`` (the table, each method's sample efficiency as in BabyAI:
the smallest N that reaches 0.99, whether pooling beats each agent's own
data at each N, and each agent's success) and ``transfer.png`` (success against N, log axis).
"""

from __future__ import annotations

import csv
import math
import textwrap
from pathlib import Path

import numpy as np

from ucap.experiments.figure1 import error_bars, sampling_se
from ucap.experiments.graph import Builder
from ucap.experiments.stages import Stage
from ucap.experiments.table1 import BUDGET, row_budget

#: What each row knows (:data:`ucap.experiments.table1.KNOWLEDGE`'s words).
METHODS = {
    "IL-SA (own data)": "learned",
    "IL-CA-Union (pooled)": "learned",
    "IL-CA-AH (pooled)": "learned",
    "UCAP (action-space, pooled)": "learned",
    "Single-agent planners (own data)": "learned",
    "UCAP (action-space, pooled), true dynamics": "learned + true dynamics",
}
#: The families whose pooled and own-data rows answer "does pooling help?".
FAMILIES = {"IL": ("IL-SA (own data)", ("IL-CA-Union (pooled)", "IL-CA-AH (pooled)")),
            "planner": ("Single-agent planners (own data)", ("UCAP (action-space, pooled)",))}
#: Rows also evaluated on validation layouts (the run scale's ``curve_episodes`` per agent), so the N where
#: single-agent planners fall short is chosen without test layouts (:func:`shortfall`: Figure 1's N).
VALIDATED = {f"{m}, validation layouts": m for m in ("UCAP (action-space, pooled)", "Single-agent planners (own data)")}
#: Success that counts as solving the level (BabyAI's sample-efficiency threshold).
SOLVED = 0.99
#: A row's columns around its per-agent ones (:func:`summarize`), in the CSV's order.
LEADING = ("method", "knowledge", "episodes_per_agent", "seeds", "success", "stderr", "sampling_se")
TRAILING = (*BUDGET, "ivd_cpu_minutes")


def transfer_stages(builder: Builder, seeds: int) -> dict:
    """``{n: {method: [per seed: [evaluation stages]]}}``; each stage's result is ``{agent: success}``."""
    agents, plan = builder.train_agents, {}
    for n in sorted(builder.preset.transfer_grid):
        scarce = builder.scarce(n)  # at the full size, the builder itself: Table 1's models
        rows = {method: [] for method in METHODS}
        for seed in range(seeds):
            pooled = scarce.planner(seed)
            rows["IL-SA (own data)"].append([scarce.evaluate(scarce.il(seed, "sa", f"{a}-train", f"{a}-val", agent=a),
                                                             [a]) for a in agents])
            rows["IL-CA-Union (pooled)"].append([scarce.evaluate(scarce.il(seed, "union"), agents)])
            rows["IL-CA-AH (pooled)"].append([scarce.evaluate(scarce.il(seed, "heads"), agents)])
            rows["UCAP (action-space, pooled)"].append([scarce.evaluate(pooled, agents)])
            rows["UCAP (action-space, pooled), true dynamics"].append([scarce.evaluate(pooled, agents,
                                                                                       dynamics="true")])
            single = {a: scarce.planner(seed, f"{a}-train", f"{a}-val", "none") for a in agents}
            rows["Single-agent planners (own data)"].append([scarce.evaluate(single[a], [a]) for a in agents])
            on_val = {"split": "val", "episodes": builder.preset.curve_episodes}
            validated = {"UCAP (action-space, pooled)": [scarce.evaluate(pooled, agents, **on_val)],
                         "Single-agent planners (own data)": [scarce.evaluate(single[a], [a], **on_val) for a in agents]}
            for name, method in VALIDATED.items():
                rows.setdefault(name, []).append(validated[method])
        plan[n] = rows
    return plan


def transfer_targets(plan: dict) -> list[Stage]:
    return [s for rows in plan.values() for runs in rows.values() for run in runs for s in run]


def summarize(plan: dict, root: Path) -> list[dict]:
    """One row per method and N: mean success over the agents (per seed, then over seeds), each agent's
    success (mean over seeds) and the mean budget per model."""
    out = []
    for n, rows in plan.items():
        for method, runs in rows.items():
            per_seed = [{a: v for s in run for a, v in s.result(root).items()} for run in runs]
            values = [float(np.mean(list(r.values()))) for r in per_seed]
            se = float(np.std(values, ddof=1) / math.sqrt(len(values))) if len(values) > 1 else None
            agents = {a: float(np.mean([r[a] for r in per_seed])) for a in per_seed[0]}
            budget = row_budget([{"all": run} for run in runs], root)
            knowledge = METHODS[VALIDATED.get(method, method)]
            episodes = len(runs) * runs[0][0].config["episodes"]  # test episodes per agent, over the seeds
            out.append({"method": method, "knowledge": knowledge, "episodes_per_agent": n,
                        "seeds": len(runs), "success": float(np.mean(values)), "stderr": se,
                        "sampling_se": sampling_se(list(agents.values()), episodes), **agents, **budget})
    return out


def sample_efficiency(rows: list[dict], method: str) -> str:
    """The smallest N at which ``method`` reaches :data:`SOLVED`, with the N below it (where the curve
    crosses), or ``> largest N``."""
    points = sorted((r["episodes_per_agent"], r["success"]) for r in rows if r["method"] == method)
    for i, (n, success) in enumerate(points):
        if success >= SOLVED:
            return f"{n:,}" if i == 0 else f"{points[i - 1][0]:,} < N <= {n:,}"
    return f"> {points[-1][0]:,}"


def shortfall(rows: list[dict]) -> int:
    """The N where single-agent planners fall furthest below the pooled planner on validation layouts (the
    smallest such N on a tie): where Figure 1 asks its question."""
    by = {(r["method"], r["episodes_per_agent"]): r["success"] for r in rows}
    pooled, single = VALIDATED
    grid = sorted({n for m, n in by if m == pooled})
    return max(grid, key=lambda n: (by[(pooled, n)] - by[(single, n)], -n))


def pooling_verdicts(rows: list[dict]) -> list[str]:
    """For each N and family, whether the best pooled row beats the agents' own data, and by how much: a gap
    counts only beyond twice its standard error over the test episodes (the seeds' spread comes on top)."""
    by = {(r["method"], r["episodes_per_agent"]): r for r in rows}
    lines = []
    for n in sorted({r["episodes_per_agent"] for r in rows}):
        parts = []
        for family, (own, pooled) in FAMILIES.items():
            best = max(pooled, key=lambda m: by[(m, n)]["success"])
            mine, theirs = by[(own, n)], by[(best, n)]
            gap = theirs["success"] - mine["success"]
            noise = 2 * math.hypot(mine.get("sampling_se", 0.0), theirs.get("sampling_se", 0.0))
            verdict = "pooling helps" if gap > noise else "pooling hurts" if gap < -noise else "no clear difference"
            parts.append(f"{family}: {verdict} ({best} {theirs['success']:.3f} against {own} {mine['success']:.3f}, "
                         f"{gap:+.3f}, 2 s.e. {noise:.3f})")
        lines.append(f"- N = {n:,}: " + "; ".join(parts))
    return lines


def write_transfer(rows: list[dict], out: Path, title: str, to_run: list[int] = ()) -> list[Path]:
    """The CSV, table and plot of ``rows``; ``to_run``: the N of the grid not finished yet (a run still going,
    or interrupted), said in the title and under it."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    grid = sorted({r["episodes_per_agent"] for r in rows})
    if to_run:
        title += f" (so far: N = {', '.join(f'{n:,}' for n in sorted(to_run))} still to run)"
    agents = [k for k in rows[0] if k not in {*LEADING, *TRAILING}]
    with open(out / "transfer.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=[*LEADING, *agents, *TRAILING])
        writer.writeheader()
        writer.writerows(rows)
    by = {(r["method"], r["episodes_per_agent"]): r for r in rows}
    partial = ([f"**Partial results.** The run has not finished N = {', '.join(f'{n:,}' for n in sorted(to_run))}: "
                "the sample efficiency, the verdicts and Figure 1's N below are over the finished N alone.", ""]
               if to_run else [])
    md = [f"# {title}", "", *partial, "| method | knowledge | " + " | ".join(f"N = {n:,}" for n in grid)
          + f" | N to reach {SOLVED} |", "|---|---|" + "---|" * (len(grid) + 1)]
    for method, knowledge in METHODS.items():
        cells = []
        for n in grid:
            r = by[(method, n)]
            cells.append(f"{r['success']:.3f}" + (f" ({r['stderr']:.3f})" if r["stderr"] is not None else ""))
        md.append(f"| {method} | {knowledge} | " + " | ".join(cells) + f" | {sample_efficiency(rows, method)} |")
    md += ["", f"Mean test success over agents {', '.join(agents)} (standard error over seeds; none with one seed). "
           "N: training episodes per agent; a pooled model trains on all agents' N. The sample efficiency is the "
           f"smallest N of the grid at which the row reaches {SOLVED} (BabyAI's measure), or where it crosses.",
           "", "Does pooling beat each agent's own data? (A gap counts beyond twice its standard error over the test "
           "episodes, 2 s.e.; the spread over training seeds comes on top of it.)", "", *pooling_verdicts(rows), "",
           "On validation layouts (what chooses Figure 1's N, never the test layouts):", "",
           "| planners | " + " | ".join(f"N = {n:,}" for n in grid) + " |", "|---|" + "---|" * len(grid),
           *(f"| {VALIDATED[m]} | " + " | ".join(f"{by[(m, n)]['success']:.3f}" for n in grid) + " |" for m in VALIDATED),
           "", f"Single-agent planners fall furthest below the pooled planner on validation layouts at N = "
               f"{shortfall(rows):,}.", "",
           "Budget per model (mean over the row's models): CPU-minutes, steps, samples seen, step kept by validation.",
           "", "| method | " + " | ".join(f"N = {n:,}" for n in grid) + " |", "|---|" + "---|" * len(grid)]
    for method in METHODS:
        md.append(f"| {method} | " + " | ".join(
            f"{by[(method, n)]['cpu_minutes']:.1f} min, {by[(method, n)]['steps']:,.0f} steps, "
            f"{by[(method, n)]['samples'] / 1e6:.2f}M, best {by[(method, n)]['best_step']:,.0f}" for n in grid) + " |")
    md += ["", "Per agent (test success; the mean is the table's above):", ""]
    for n in grid:
        md += [f"| N = {n:,} | " + " | ".join(agents) + " | mean |", "|---|" + "---|" * (len(agents) + 1)]
        md += [f"| {method} | " + " | ".join(f"{by[(method, n)][a]:.3f}" for a in agents)
               + f" | {by[(method, n)]['success']:.3f} |" for method in METHODS]
        md.append("")
    (out / "transfer.md").write_text("\n".join(md).rstrip("\n") + "\n")

    fig, ax = plt.subplots(figsize=(7, 5.2))
    for method in METHODS:
        points = [by[(method, n)] for n in grid]
        ax.errorbar(grid, [p["success"] for p in points], yerr=error_bars([p["stderr"] for p in points]),
                    marker="o", capsize=3, label=method, linestyle="--" if METHODS[method] != "learned" else "-")
    ax.set_xscale("log")
    ax.set_xticks(grid, [f"{n:,}" for n in grid])
    ax.minorticks_off()
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("training episodes per agent (N)")
    ax.set_ylabel(f"test success, mean over agents {agents[0]}-{agents[-1]}" if len(agents) > 2
                  else "test success")
    ax.set_title(textwrap.fill(title, 80), fontsize=9)
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=3)  # below: no point hidden
    fig.tight_layout()
    fig.savefig(out / "transfer.png", dpi=120)
    plt.close(fig)
    return [out / "transfer.md", out / "transfer.csv", out / "transfer.png"]
