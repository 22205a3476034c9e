"""Every method on every agent, one column each: where Table 1 is more than a run scale affords (the maze).

UCAP's rows are the pooled planner of Table 1 (the training agents' data, action-space conditioning) with one
IVD per agent: fully learned (plans snapped with the learned dynamics model), with the true dynamics (the
hand-coded primitive table) as a reference, and the learned ceiling (its grounding, then shortest paths on the
learned dynamics). Beside them, Table 1's imitation baselines trained with the same care: IL-SA-Small (one
policy per agent on its own data), IL-CA-Union and IL-CA-AH (pooled over the training agents). Each agent is
its own column, then the means over the training agents and over the held-out ones, each the mean (standard
error) over seeds. Every stage is Table 1's own, so after ``table1`` in the same ``--out`` nothing new runs.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from ucap.experiments.figure1 import mean_se
from ucap.experiments.graph import Builder
from ucap.experiments.table1 import BUDGET, CEILING, KNOWLEDGE_NOTE, row_budget

#: UCAP's rows and the inference each changes.
UCAP_ROWS = {"UCAP (action-space)": {}, "UCAP (action-space), true dynamics": {"dynamics": "true"}}
#: The pooled imitation baselines and their variant.
POOLED_IL = {"IL-CA-Union": "union", "IL-CA-AH": "heads"}
ROWS = [*UCAP_ROWS, CEILING, "IL-SA-Small", *POOLED_IL]
KNOWLEDGE = dict.fromkeys(ROWS, "learned") | {"UCAP (action-space), true dynamics": "learned + true dynamics"}


def agents_stages(builder: Builder, seeds: int) -> dict:
    """``{row: [per seed: {"id": [evaluations], "ood": [evaluations]}]}``, Table 1's evaluations of these rows."""
    plan = {row: [] for row in ROWS}
    columns = (("id", builder.train_agents), ("ood", builder.heldout_agents))
    for seed in range(seeds):
        model = builder.planner(seed)
        for row, inference in UCAP_ROWS.items():
            plan[row].append({column: [builder.evaluate(model, agents, **inference)] for column, agents in columns})
        plan[CEILING].append({column: [builder.learned_path(model, agents)] for column, agents in columns})
        plan["IL-SA-Small"].append({column: [builder.evaluate(builder.il(seed, "sa", f"{a}-train", f"{a}-val", agent=a),
                                                              [a]) for a in agents] for column, agents in columns})
        for row, variant in POOLED_IL.items():
            pooled = builder.il(seed, variant)
            plan[row].append({column: [builder.evaluate(pooled, agents)] for column, agents in columns})
    return plan


def agents_targets(plan: dict) -> list:
    return [s for runs in plan.values() for run in runs for stages in run.values() for s in stages]


def summarize(plan: dict, root: Path) -> list[dict]:
    """One row per method: each agent's success, the training and held-out means, and the budget per model."""
    rows = []
    for row, runs in plan.items():
        out = {"method": row, "knowledge": KNOWLEDGE[row], "seeds": len(runs), **row_budget(runs, root)}
        per_seed = [{a: v for stages in run.values() for s in stages for a, v in s.result(root).items()}
                    for run in runs]
        for agent in per_seed[0]:
            out[agent], out[f"{agent}_se"] = mean_se([r[agent] for r in per_seed])
        for column in ("id", "ood"):
            agents = [a for s in runs[0][column] for a in s.result(root)]
            out[column], out[f"{column}_se"] = mean_se([float(np.mean([r[a] for a in agents])) for r in per_seed])
        out["agents"] = list(per_seed[0])
        rows.append(out)
    return rows


def _fmt(mean: float, se: float | None) -> str:
    return f"{mean:.3f} ({se:.3f})" if se is not None else f"{mean:.3f}"


def write_agents(rows: list[dict], out: Path, title: str, train_agents: list[str]) -> list[Path]:
    """``agents.md`` and ``agents.csv``."""
    out.mkdir(parents=True, exist_ok=True)
    agents = rows[0]["agents"]
    heldout = [a for a in agents if a not in train_agents]
    md = [f"# {title}", "",
          "| method | knowledge | " + " | ".join(agents) + f" | training agents ({len(agents) - len(heldout)}) | "
          f"held out ({len(heldout)}) | CPU-min | steps | best step |",
          "|---|---|" + "---|" * (len(agents) + 5)]
    for r in rows:
        md.append(f"| {r['method']} | {r['knowledge']} | " + " | ".join(_fmt(r[a], r[f'{a}_se']) for a in agents)
                  + f" | {_fmt(r['id'], r['id_se'])} | {_fmt(r['ood'], r['ood_se'])} | {r['cpu_minutes']:.1f} | "
                  f"{r['steps']:,.0f} | {r['best_step']:,.0f} |")
    ivds = f" IVDs: {rows[0]['ivd_cpu_minutes']:.1f} CPU-min each." if rows[0].get("ivd_cpu_minutes") else ""
    md += ["", "Success on the test layouts, mean (standard error over seeds; none with one seed). Budget per model: "
           "training CPU-minutes (every thread), steps and the step of the checkpoint kept by validation loss (the "
           "learned ceiling's are its planner's: it uses the planner's grounding); UCAP's IVDs are apart." + ivds,
           KNOWLEDGE_NOTE]
    (out / "agents.md").write_text("\n".join(md) + "\n")
    fields = ["method", "knowledge", "seeds", *[f for a in agents for f in (a, f"{a}_se")], "id", "id_se", "ood",
              "ood_se", *BUDGET, "ivd_cpu_minutes"]
    with open(out / "agents.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        writer.writeheader()
        writer.writerows({k: (f"{v:.4f}" if isinstance(v, float) else "" if v is None else v) for k, v in r.items()}
                         for r in rows)
    return [out / "agents.md", out / "agents.csv"]
