"""Table 1 of the paper: every method on in-distribution agents (0-5) and unseen agents (6-7).

Rows and how each cell is measured, per seed (the paper):

* IL-SA-Small / IL-SA-Large: each agent's own single-agent policy, trained on
  its ``<agent>-train`` (small) or ``<agent>-large`` dataset;
* IL-CA-Union, IL-CA-AH, UCAP: one model trained on the pooled data of
  agents 0-5, evaluated on every agent (unseen ones through the union's
  masked logits, a borrowed head, or action-space conditioning + the agent's
  own IVD);
* "... Finetuned": the pooled model finetuned on each unseen agent's own
  data; the unseen column is each agent with its own finetuned model, the
  in-distribution column the mean over both finetuned models (forgetting).

Every UCAP row above is fully learned: its plans are snapped with the
learned dynamics model (:mod:`ucap.models.dynamics`). Rows beyond the paper (marked
"ours") separate where the gains come from:

* IL-CA-Union without its grounding stage (the paper's network; every IL row
  above has the grounding stage, as the planner has);
* UCAP with its plans executed as sampled: no search or projection, the IVD
  labels the planned frames and 3 planned actions run per plan (the paper's
  inference, at the presets' sampler and NFE);
* UCAP with one-step snapping: each planned frame snapped to the nearest
  one-action successor (``snap="feasible"``) instead of the agent's shortest
  chain to where the plan ends (``reach``, the presets' default);
* UCAP whose planner trained on procedurally generated embodiments
  (``procedural-train``: the training agents and random action spaces, as
  many episodes in all as the pooled set; :mod:`ucap.world.procedural`), so agents
  6-7 are a new point among many rather than beyond six;
* the pooled and the procedural planner with the hand-coded primitive table
  (``dynamics="true"``) instead of the learned dynamics;
* a fully learned ceiling: the shortest path on the learned dynamics (those
  UCAP snaps with) to the cell the pooled planner's learned grounding stage
  picks, with no plans and no IVD: what UCAP loses below it is lost between its
  plans, its snapping and its IVDs (docs/experiments/attribution.md);
* an oracle ceiling: the same search on the true dynamics.

The ``knowledge`` column says what each row knows (:data:`KNOWLEDGE`).

A cell is the mean over agents; the table shows mean (standard error) over
seeds next to the paper's numbers. Each row also carries its training budget
per model (CPU-minutes over every thread, steps, samples seen, and the step of
the checkpoint kept by validation loss), summed with the pooled model's for a
finetuned one; UCAP's IVDs are listed apart.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from ucap.experiments.graph import Builder
from ucap.experiments.stages import Stage

#: The paper's Table 1 (GoToDistractor, 4 seeds): (ID mean, s.e., OOD mean, s.e.).
PAPER = {
    "IL-SA-Small": (0.504, 0.006, 0.514, 0.018),
    "IL-CA-Union": (0.812, 0.005, 0.026, 0.002),
    "IL-CA-Union Finetuned": (0.803, 0.029, 0.703, 0.031),
    "IL-CA-AH": (0.801, 0.018, 0.016, 0.005),
    "IL-CA-AH Finetuned": (0.811, 0.037, 0.742, 0.044),
    "UCAP (action-space)": (0.892, 0.053, 0.541, 0.034),
    "UCAP Finetuned": (0.872, 0.046, 0.904, 0.039),
    "IL-SA-Large (upper bound)": (0.953, 0.006, 0.944, 0.001),
}
#: Rows beyond the paper: what they change against the row they ablate.
OURS = {
    "IL-CA-Union, no grounding stage (ours)": {"il": {"goal_loss": 0.0}},
    "UCAP, plans executed as sampled, no search (ours)": {"inference": {"snap": "none", "execute": 3}},
    "UCAP, one-step snapping (ours)": {"inference": {"snap": "feasible"}},
    "UCAP, procedural embodiments (ours)": {"planner": {"dataset": "procedural-train"}},
    "UCAP (action-space), true dynamics (ours)": {"inference": {"dynamics": "true"}},
    "UCAP, procedural embodiments, true dynamics (ours)": {"planner": {"dataset": "procedural-train"},
                                                           "inference": {"dynamics": "true"}},
}
#: The oracle ceiling row (:meth:`Builder.grounded_path` on the pooled planner).
ORACLE = "Oracle: learned grounding + shortest path on the true dynamics, no planner"
#: The fully learned ceiling row (:meth:`Builder.learned_path`): what UCAP's learned parts solve without plans.
CEILING = "Learned ceiling: learned grounding + shortest path on the learned dynamics, no planner (ours)"
ROWS = [*PAPER, *OURS, CEILING, ORACLE]
#: What a row knows: ``learned`` (every step at inference is learned), ``learned + true dynamics`` (learned
#: models, plans snapped with the hand-coded primitive table) or ``oracle`` (a ceiling, not a method).
KNOWLEDGE = {row: "learned" for row in ROWS} | {
    "UCAP (action-space), true dynamics (ours)": "learned + true dynamics",
    "UCAP, procedural embodiments, true dynamics (ours)": "learned + true dynamics",
    ORACLE: "oracle",
}
KNOWLEDGE_NOTE = ("Knowledge: learned = every step at inference is learned (the plans are snapped with the learned "
                  "dynamics model, `ucap train dynamics`); learned + true dynamics = learned models, plans snapped "
                  "with the hand-coded primitive table, which a user without a simulator does not have; oracle = "
                  "a ceiling that uses the true dynamics to plan, not a method.")


def table1_stages(builder: Builder, seeds: int) -> dict:
    """``{row: [per seed: {"id": [eval stages], "ood": [eval stages]}]}``: id = the builder's training agents,
    ood = its held-out ones."""
    train, heldout = builder.train_agents, builder.heldout_agents
    plan = {row: [] for row in ROWS}
    for seed in range(seeds):
        for row, dataset in (("IL-SA-Small", "train"), ("IL-SA-Large (upper bound)", "large")):
            evals = {a: builder.evaluate(builder.il(seed, "sa", f"{a}-{dataset}", f"{a}-val", agent=a), [a])
                     for a in train + heldout}
            plan[row].append({"id": [evals[a] for a in train], "ood": [evals[a] for a in heldout]})
        pooled = {"IL-CA-Union": builder.il(seed, "union"), "IL-CA-AH": builder.il(seed, "heads"),
                  "UCAP (action-space)": builder.planner(seed)}
        for row, change in OURS.items():
            if "il" in change:
                model, inference = builder.il(seed, "union", **change["il"]), {}
            else:
                model = builder.planner(seed, **change.get("planner", {}))
                inference = change.get("inference", {})
            plan[row].append({column: [builder.evaluate(model, agents, **inference)]
                              for column, agents in (("id", train), ("ood", heldout))})
        plan[ORACLE].append({column: [builder.grounded_path(pooled["UCAP (action-space)"], agents)]
                             for column, agents in (("id", train), ("ood", heldout))})
        plan[CEILING].append({column: [builder.learned_path(pooled["UCAP (action-space)"], agents)]
                              for column, agents in (("id", train), ("ood", heldout))})
        for row, model in pooled.items():
            plan[row].append({"id": [builder.evaluate(model, train)], "ood": [builder.evaluate(model, heldout)]})
            kind = "planner" if model.kind == "planner" else "il"
            tuned = {a: builder.finetune(model, kind, a) for a in heldout}
            name = "UCAP Finetuned" if kind == "planner" else f"{row} Finetuned"
            plan[name].append({"id": [builder.evaluate(m, train) for m in tuned.values()],
                               "ood": [builder.evaluate(m, [a]) for a, m in tuned.items()]})
    return plan


def curve_stages(builder: Builder, plan: dict) -> dict:
    """Learning curves: ``{row: [per seed: {snapshot file: [evaluations on val layouts]}]}`` of every
    row with a pooled or single-agent model of its own (not the finetuned ones), on agents 0-5, each
    snapshot of each model (the preset's ``snapshot_steps``) on ``preset.curve_episodes`` per agent."""
    curves = {}
    for row, runs in plan.items():
        if "Finetuned" in row or row in (ORACLE, CEILING) or row in OURS and "il" not in OURS[row]:
            continue
        curves[row] = []
        for run in runs:
            by_snapshot: dict[str, list[Stage]] = {}
            for evaluation in run["id"]:
                model = evaluation.inputs["model"]
                for step in model.config["train"].get("snapshot_steps", ()):
                    name = f"snapshot-step{step}.pt"
                    by_snapshot.setdefault(name, []).append(builder.evaluate(
                        model, evaluation.config["agents"], checkpoint=name, split="val",
                        episodes=builder.preset.curve_episodes))
            curves[row].append(by_snapshot)
    return curves


def all_stages(plan: dict) -> list[Stage]:
    return [s for runs in plan.values() for run in runs for part in run.values() for s in part]


def curve_points(curves: dict, root: Path) -> dict:
    """``{row: [(CPU-minutes, val success), ...]}`` by snapshot, means over the row's models and seeds."""
    points = {}
    for row, runs in curves.items():
        names = sorted({n for run in runs for n in run}, key=lambda n: int(n.removeprefix("snapshot-step")[:-3]))
        points[row] = []
        for name in names:
            stages = [s for run in runs for s in run.get(name, [])]
            minutes = [s.inputs["model"].result(root)["snapshots"][name] for s in stages]
            points[row].append((float(np.mean(minutes)), _cell(stages, root)))
    return points


def write_curves(points: dict, out: Path, title: str) -> tuple[Path, Path]:
    """``learning-curves.csv`` and ``.png``: validation success against training CPU-minutes per model."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    with open(out / "learning-curves.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["method", "cpu_minutes", "val_success"])
        for row, pts in points.items():
            writer.writerows([row, f"{m:.5f}", f"{v:.4f}"] for m, v in pts)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for row, pts in points.items():
        if pts:
            ax.plot(*zip(*pts), marker="o", label=row)
    ax.set_xscale("log")
    ax.set_xlabel("training CPU-minutes per model (every thread)")
    ax.set_ylabel("success, agents 0-5 (validation layouts)")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "learning-curves.png", dpi=120)
    plt.close(fig)
    return out / "learning-curves.csv", out / "learning-curves.png"


def _cell(stages: list[Stage], root: Path) -> float:
    """Mean success over the agents of these evaluations (each stage: one model on some agents)."""
    per_model = [np.mean(list(s.result(root).values())) for s in stages]
    return float(np.mean(per_model))


BUDGET = ("cpu_minutes", "steps", "samples", "best_step")


def _model_budget(evaluation: Stage, root: Path) -> dict:
    """Training cost of the model an evaluation reads: its run, plus the run it was finetuned or distilled from."""
    total, model = dict.fromkeys(BUDGET, 0.0), evaluation.inputs["model"]
    while model is not None and model.kind in ("il", "planner", "finetune", "distill"):
        result = model.result(root)
        for key in BUDGET:
            total[key] += float(result.get(key, math.nan))
        model = model.inputs.get("model")
    return total


def row_budget(runs: list[dict], root: Path) -> dict:
    """A row's mean budget per model, over every model it evaluates (each once) and every seed."""
    evaluations = {s.inputs["model"].key: s for run in runs for part in run.values() for s in part}
    budgets = [_model_budget(s, root) for s in evaluations.values()]
    out = {key: float(np.mean([b[key] for b in budgets])) for key in BUDGET}
    ivds = {dep.key: dep for s in evaluations.values() for name, dep in s.inputs.items() if name.startswith("ivd:")}
    out["ivd_cpu_minutes"] = float(np.mean([float(d.result(root).get("cpu_minutes", math.nan))
                                            for d in ivds.values()])) if ivds else None
    return out


def summarize(plan: dict, root: Path) -> list[dict]:
    rows = []
    for row, runs in plan.items():
        out = {"method": row, "knowledge": KNOWLEDGE[row], "seeds": len(runs), **row_budget(runs, root)}
        for column in ("id", "ood"):
            values = [_cell(run[column], root) for run in runs]
            out[column] = float(np.mean(values))
            out[f"{column}_se"] = float(np.std(values, ddof=1) / math.sqrt(len(values))) if len(values) > 1 else None
            out[f"{column}_seeds"] = values
        paper = PAPER.get(row, (None,) * 4)
        out.update(paper_id=paper[0], paper_id_se=paper[1], paper_ood=paper[2], paper_ood_se=paper[3])
        rows.append(out)
    return rows


def _fmt(mean: float | None, se: float | None) -> str:
    if mean is None:
        return "-"
    return f"{mean:.3f} ({se:.3f})" if se is not None else f"{mean:.3f}"


def _budget_cells(r: dict) -> str:
    return f"{r['cpu_minutes']:.1f} | {r['steps']:,.0f} | {r['samples'] / 1e6:.2f}M | {r['best_step']:,.0f}"


def write_table(rows: list[dict], out: Path, title: str) -> tuple[Path, Path]:
    out.mkdir(parents=True, exist_ok=True)
    md = [f"# {title}", "", "| method | knowledge | ID agents (0-5) | paper | unseen agents (6-7) | paper | "
                            "CPU-min | steps | samples | best step |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        md.append(f"| {r['method']} | {r['knowledge']} | {_fmt(r['id'], r['id_se'])} | "
                  f"{_fmt(r['paper_id'], r['paper_id_se'])} | "
                  f"{_fmt(r['ood'], r['ood_se'])} | {_fmt(r['paper_ood'], r['paper_ood_se'])} | {_budget_cells(r)} |")
    ivd = [r["ivd_cpu_minutes"] for r in rows if r.get("ivd_cpu_minutes") is not None]
    md += ["", "Mean success rate (standard error over seeds; none with one seed). Paper: GoToDistractor, 4 seeds.",
           "Budget per model: training CPU-minutes (every thread), optimisation steps, samples seen, and the step "
           "of the checkpoint kept by validation loss (below the steps: the run had reached its best); a "
           "finetuned row adds its pooled model's."
           + (f" UCAP also uses one IVD per agent ({np.mean(ivd):.1f} CPU-min each)." if ivd else ""),
           KNOWLEDGE_NOTE]
    (out / "table1.md").write_text("\n".join(md) + "\n")
    with open(out / "table1.csv", "w", newline="") as f:
        fields = ["method", "knowledge", "seeds", "id", "id_se", "ood", "ood_se", "paper_id", "paper_id_se", "paper_ood",
                  "paper_ood_se", *BUDGET, "ivd_cpu_minutes"]
        writer = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    return out / "table1.md", out / "table1.csv"
