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

A cell is the mean over agents; the table shows mean (standard error) over
seeds next to the paper's numbers.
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
ROWS = list(PAPER)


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
        for row, model in pooled.items():
            plan[row].append({"id": [builder.evaluate(model, train)], "ood": [builder.evaluate(model, heldout)]})
            kind = "planner" if model.kind == "planner" else "il"
            tuned = {a: builder.finetune(model, kind, a) for a in heldout}
            name = "UCAP Finetuned" if kind == "planner" else f"{row} Finetuned"
            plan[name].append({"id": [builder.evaluate(m, train) for m in tuned.values()],
                               "ood": [builder.evaluate(m, [a]) for a, m in tuned.items()]})
    return plan


def all_stages(plan: dict) -> list[Stage]:
    return [s for runs in plan.values() for run in runs for part in run.values() for s in part]


def _cell(stages: list[Stage], root: Path) -> float:
    """Mean success over the agents of these evaluations (each stage: one model on some agents)."""
    per_model = [np.mean(list(s.result(root).values())) for s in stages]
    return float(np.mean(per_model))


def summarize(plan: dict, root: Path) -> list[dict]:
    rows = []
    for row, runs in plan.items():
        out = {"method": row, "seeds": len(runs)}
        for column in ("id", "ood"):
            values = [_cell(run[column], root) for run in runs]
            out[column] = float(np.mean(values))
            out[f"{column}_se"] = float(np.std(values, ddof=1) / math.sqrt(len(values))) if len(values) > 1 else None
            out[f"{column}_seeds"] = values
        paper = PAPER[row]
        out.update(paper_id=paper[0], paper_id_se=paper[1], paper_ood=paper[2], paper_ood_se=paper[3])
        rows.append(out)
    return rows


def _fmt(mean: float, se: float | None) -> str:
    return f"{mean:.3f} ({se:.3f})" if se is not None else f"{mean:.3f}"


def write_table(rows: list[dict], out: Path, title: str) -> tuple[Path, Path]:
    out.mkdir(parents=True, exist_ok=True)
    md = [f"# {title}", "", "| method | ID agents (0-5) | paper | unseen agents (6-7) | paper |", "|---|---|---|---|---|"]
    for r in rows:
        md.append(f"| {r['method']} | {_fmt(r['id'], r['id_se'])} | {_fmt(r['paper_id'], r['paper_id_se'])} | "
                  f"{_fmt(r['ood'], r['ood_se'])} | {_fmt(r['paper_ood'], r['paper_ood_se'])} |")
    md += ["", "Mean success rate (standard error over seeds; none with one seed). "
               "Paper: GoToDistractor, 4 seeds."]
    (out / "table1.md").write_text("\n".join(md) + "\n")
    with open(out / "table1.csv", "w", newline="") as f:
        fields = ["method", "seeds", "id", "id_se", "ood", "ood_se", "paper_id", "paper_id_se", "paper_ood",
                  "paper_ood_se"]
        writer = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    return out / "table1.md", out / "table1.csv"
