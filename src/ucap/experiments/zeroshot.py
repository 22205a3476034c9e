"""``ucap reproduce zeroshot``: agents no planner trained on, with no data of their own.

Columns: the held-out agents (6-7 by default) and :data:`NEW_AGENTS`, three
embodiments defined here (none is a training agent, a held-out agent or one
of the procedural draws of the quick preset). Rows: planner designs, each
with the agents' own IVDs (held-out agents only: they need the agent's data)
and with the universal IVD (trained on the training agents' pooled data; it
labels any agent, so a new agent needs nothing but its action list):

* UCAP, paper protocol: the pooled planner with its learned parts alone
  (no snapping to feasible successors, 3 planned actions run per plan);
* UCAP (action-space): the pooled planner with the presets' inference, and
  with the earlier default snapping (each planned frame to its nearest
  one-action successor);
* UCAP, procedural embodiments: the planner trained on the training agents
  plus random embodiments (:mod:`ucap.procedural`), the presets' inference,
  and with its learned parts alone.

The own-IVD cells are the same stages as Table 1's, so a ``table1`` run in the
same ``--out`` shares them.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from ucap.embodiments import register_embodiment
from ucap.experiments.graph import Builder

_INTERACTIONS = ["pickup", "drop", "toggle", "done"]
#: Three new agents: their moves and turns (plus the interactions every paper agent has).
NEW_AGENTS = {
    "reverser": ["right", "backward", "turn_around"],
    "backstrafer": ["left", "backward", "left_move_no_turn"],
    "wsad_diagonal": ["right_move", "down_move", "left_move", "up_move", "diagonal_left", "diagonal_right"],
}
#: Row -> (planner training set, inference changes).
DESIGNS = {
    "UCAP, paper protocol (learned parts alone)": ("pooled-train", {"snap": "none", "execute": 3}),
    "UCAP (action-space)": ("pooled-train", {}),
    "UCAP (action-space), one-step snapping": ("pooled-train", {"snap": "feasible"}),
    "UCAP, procedural embodiments": ("procedural-train", {}),
    "UCAP, procedural embodiments, learned parts alone": ("procedural-train", {"snap": "none", "execute": 3}),
}


def new_agents() -> list[str]:
    """Register :data:`NEW_AGENTS`; their names. Their ids are those of their action sets
    (:func:`ucap.procedural.set_id`, past the user ids), so no agent a user defines by name can clash."""
    from ucap.embodiments import primitive
    from ucap.procedural import set_id

    names = []
    for name, moves in NEW_AGENTS.items():
        actions = [primitive(a).id for a in [*moves, *_INTERACTIONS]]
        names.append(register_embodiment(name, actions, id=set_id(actions)).name)
    return names


def zeroshot_stages(builder: Builder, seeds: int, extra_agents: list[str]) -> dict:
    """``{(row, ivd): [per seed: evaluation stage]}``; own IVDs on the held-out agents, the universal IVD on
    those and ``extra_agents``."""
    plan = {}
    for row, (dataset, inference) in DESIGNS.items():
        for seed in range(seeds):
            model = builder.planner(seed, dataset=dataset)
            plan.setdefault((row, "own"), []).append(builder.evaluate(model, builder.heldout_agents, **inference))
            plan.setdefault((row, "universal"), []).append(builder.evaluate(
                model, [*builder.heldout_agents, *extra_agents], ivd="universal", **inference))
    return plan


def summarize(plan: dict, root: Path) -> list[dict]:
    """One record per (row, IVD, agent): mean success and its standard error over seeds."""
    records = []
    for (row, ivd), stages in plan.items():
        results = [s.result(root) for s in stages]
        for agent in results[0]:
            values = [r[agent] for r in results]
            se = float(np.std(values, ddof=1) / math.sqrt(len(values))) if len(values) > 1 else None
            records.append({"method": row, "ivd": ivd, "agent": agent, "success": float(np.mean(values)),
                            "se": se, "seeds": len(values)})
    return records


def write_zeroshot(records: list[dict], out: Path, title: str) -> tuple[Path, Path]:
    """``zeroshot.csv`` (one line per cell) and ``zeroshot.md`` (rows x agents)."""
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "zeroshot.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["method", "ivd", "agent", "success", "se", "seeds"])
        writer.writeheader()
        writer.writerows(records)
    agents = list(dict.fromkeys(r["agent"] for r in records))
    cells = {(r["method"], r["ivd"], r["agent"]): r for r in records}
    md = [f"# {title}", "", "| method | IVD | " + " | ".join(agents) + " |", "|---|---|" + "---|" * len(agents)]
    for method, ivd in dict.fromkeys((r["method"], r["ivd"]) for r in records):
        row = [cells.get((method, ivd, a)) for a in agents]
        md.append(f"| {method} | {ivd} | " + " | ".join(
            "-" if c is None else f"{c['success']:.3f}" + (f" ({c['se']:.3f})" if c["se"] is not None else "")
            for c in row) + " |")
    md += ["", "Test success per agent (standard error over seeds; none with one seed). No planner trained on these "
               "agents; 'own' IVDs trained on each agent's data, the universal IVD on the training agents' only."]
    (out / "zeroshot.md").write_text("\n".join(md) + "\n")
    return out / "zeroshot.md", out / "zeroshot.csv"
