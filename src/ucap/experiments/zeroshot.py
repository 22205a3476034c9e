"""``ucap reproduce zeroshot``: agents no planner trained on, with no data of their own.

Columns: the held-out agents (6-7 by default) and :data:`NEW_AGENTS`, three
embodiments defined here (none is a training agent, a held-out agent or one
of the procedural draws of the quick preset). Rows: planner designs, each
with the agents' own IVDs (held-out agents only: they need the agent's data)
and with the universal IVD (trained on the training agents' pooled data; it
labels any agent, so a new agent needs nothing but its action list):

* UCAP, plans executed as sampled: the pooled planner with no search or
  projection (the IVD labels its frames, 3 planned actions run per plan);
* UCAP (action-space): the pooled planner with the presets' inference (its
  plans snapped with the learned dynamics), with one-step snapping (each
  planned frame to its nearest one-action successor), and with the true
  dynamics (the hand-coded primitive table) instead of the learned;
* UCAP, procedural embodiments: the planner trained on the training agents
  plus random embodiments (:mod:`ucap.world.procedural`), the presets' inference,
  with the true dynamics, and with its plans executed as sampled;
* the ceilings of Table 1: shortest paths to the cell the pooled planner's
  grounding picks (no plans, no IVD), on the learned dynamics (fully learned)
  and on the true dynamics (the oracle).

A new agent with a primitive no training agent has (reverser's
``turn_around``) gives the learned dynamics its first
:data:`ucap.experiments.graph.NEW_PRIMITIVE_EPISODES` episodes; nothing else
learns from it.

The own-IVD cells are the same stages as Table 1's, so a ``table1`` run in the
same ``--out`` shares them.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from ucap.core.embodiments import register_embodiment
from ucap.experiments.graph import NEW_PRIMITIVE_EPISODES, Builder
from ucap.experiments.table1 import CEILING, KNOWLEDGE_NOTE, ORACLE

_INTERACTIONS = ["pickup", "drop", "toggle", "done"]
#: Three new agents: their moves and turns (plus the interactions every paper agent has).
NEW_AGENTS = {
    "reverser": ["right", "backward", "turn_around"],
    "backstrafer": ["left", "backward", "left_move_no_turn"],
    "wsad_diagonal": ["right_move", "down_move", "left_move", "up_move", "diagonal_left", "diagonal_right"],
}
#: Row -> (planner training set, inference changes).
DESIGNS = {
    "UCAP, plans executed as sampled, no search": ("pooled-train", {"snap": "none", "execute": 3}),
    "UCAP (action-space)": ("pooled-train", {}),
    "UCAP (action-space), one-step snapping": ("pooled-train", {"snap": "feasible"}),
    "UCAP (action-space), true dynamics": ("pooled-train", {"dynamics": "true"}),
    "UCAP, procedural embodiments": ("procedural-train", {}),
    "UCAP, procedural embodiments, true dynamics": ("procedural-train", {"dynamics": "true"}),
    "UCAP, procedural embodiments, plans executed as sampled": ("procedural-train", {"snap": "none", "execute": 3}),
}

#: Rows also labelled by the learned dynamics (:mod:`ucap.act.label`), beside the universal IVD.
LABELLED = ("UCAP, plans executed as sampled, no search", "UCAP (action-space)", "UCAP, procedural embodiments")
#: The rows on the validation embodiments and layouts, where the planner design and the labeller are chosen (no
#: choice reads a test agent), each with the test row of its design (its planner: :data:`DESIGNS`);
#: :func:`chosen_design` picks among them.
CHOICE_ROWS = {
    "UCAP (action-space), validation embodiments on validation layouts (where the labeller is chosen)":
        "UCAP (action-space)",
    "UCAP, procedural embodiments, validation embodiments on validation layouts (where the design is chosen)":
        "UCAP, procedural embodiments",
}


def knowledge(row: str) -> str:
    """What a row knows (Table 1's ``knowledge`` column)."""
    return "oracle" if row == ORACLE else "learned + true dynamics" if "true dynamics" in row else "learned"


def new_agents() -> list[str]:
    """Register :data:`NEW_AGENTS`; their names. Their ids are those of their action sets
    (:func:`ucap.world.procedural.set_id`, past the user ids), so no agent a user defines by name can clash."""
    from ucap.core.embodiments import primitive
    from ucap.world.procedural import set_id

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
            for ivd in ("universal", "dynamics") if row in LABELLED else ("universal",):
                plan.setdefault((row, ivd), []).append(builder.evaluate(
                    model, [*builder.heldout_agents, *extra_agents], ivd=ivd, **inference))
    from ucap.experiments.validation import validation_embodiments

    chosen_on = [e.name for e in validation_embodiments(builder.level, preset=builder.preset.data,
                                                        train_agents=builder.train_agents,
                                                        heldout_agents=builder.heldout_agents)]
    for row, design in CHOICE_ROWS.items():
        for seed in range(seeds):
            model = builder.planner(seed, dataset=DESIGNS[design][0])
            for ivd in ("universal", "dynamics"):
                plan.setdefault((row, ivd), []).append(builder.evaluate(model, chosen_on, split="val", ivd=ivd))
    for seed in range(seeds):
        agents = [*builder.heldout_agents, *extra_agents]
        plan.setdefault((CEILING, "none"), []).append(builder.learned_path(builder.planner(seed), agents))
        plan.setdefault((ORACLE, "none"), []).append(builder.grounded_path(builder.planner(seed), agents))
    return plan


def chosen_design(records: list[dict]) -> tuple[str, str, float] | None:
    """(test row, labeller, mean validation success) of the best choice row and labeller; None without them."""
    scores = {}
    for r in records:
        if r["method"] in CHOICE_ROWS:
            scores.setdefault((r["method"], r["ivd"]), []).append(r["success"])
    if not scores:
        return None
    (row, ivd), values = max(scores.items(), key=lambda item: float(np.mean(item[1])))
    return CHOICE_ROWS[row], ivd, float(np.mean(values))


def summarize(plan: dict, root: Path) -> list[dict]:
    """One record per (row, IVD, agent): mean success and its standard error over seeds."""
    records = []
    for (row, ivd), stages in plan.items():
        results = [s.result(root) for s in stages]
        for agent in results[0]:
            values = [r[agent] for r in results]
            se = float(np.std(values, ddof=1) / math.sqrt(len(values))) if len(values) > 1 else None
            records.append({"method": row, "knowledge": knowledge(row), "ivd": ivd, "agent": agent,
                            "success": float(np.mean(values)), "se": se, "seeds": len(values)})
    return records


def write_zeroshot(records: list[dict], out: Path, title: str) -> tuple[Path, Path]:
    """``zeroshot.csv`` (one line per cell) and ``zeroshot.md`` (rows x agents)."""
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "zeroshot.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["method", "knowledge", "ivd", "agent", "success", "se", "seeds"])
        writer.writeheader()
        writer.writerows(records)
    agents = list(dict.fromkeys(r["agent"] for r in records))
    cells = {(r["method"], r["ivd"], r["agent"]): r for r in records}
    md = [f"# {title}", "", "| method | knowledge | IVD | " + " | ".join(agents) + " |",
          "|---|---|---|" + "---|" * len(agents)]
    for method, ivd in dict.fromkeys((r["method"], r["ivd"]) for r in records):
        row = [cells.get((method, ivd, a)) for a in agents]
        md.append(f"| {method} | {knowledge(method)} | {ivd} | " + " | ".join(
            "-" if c is None else f"{c['success']:.3f}" + (f" ({c['se']:.3f})" if c["se"] is not None else "")
            for c in row) + " |")
    md += ["", "Test success per agent (standard error over seeds; none with one seed). No planner trained on these "
               "agents; 'own' IVDs trained on each agent's data, the universal IVD on the training agents' only. "
               "Each planner's learned dynamics learned from its own training data, plus the first "
               f"{NEW_PRIMITIVE_EPISODES} episodes of an agent with a primitive none of them has (reverser).",
           KNOWLEDGE_NOTE]
    if chosen := chosen_design(records):
        md += ["", f"Chosen on the validation embodiments and layouts: **{chosen[0]}, labelled by "
                   f"{'the learned dynamics' if chosen[1] == 'dynamics' else 'the universal IVD'}** (mean "
                   f"validation success {chosen[2]:.3f}); its test cells are the rows '{chosen[0]}', IVD "
                   f"'{chosen[1]}'."]
    (out / "zeroshot.md").write_text("\n".join(md) + "\n")
    return out / "zeroshot.md", out / "zeroshot.csv"
