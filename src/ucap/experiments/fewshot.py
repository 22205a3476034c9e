"""Few-shot (beyond the paper): how many episodes a new agent needs, ``ucap reproduce fewshot``.

For each held-out agent (6 and 7 by default: :attr:`Builder.heldout_agents`)
and each N of the run scale's ``fewshot_grid``, the agent's first N training
episodes feed four methods, each evaluated on the agent's test layouts as
Table 1 evaluates (the preset's test episodes and inference):

* **UCAP, new IVD only**: Table 1's pooled planner, unchanged, with an IVD
  trained on the N episodes (the paper's claim: a new agent needs only an IVD);
* **UCAP, planner finetuned + new IVD**: the pooled planner finetuned on the
  N episodes, with that same IVD;
* **IL-CA-Union / IL-CA-AH Finetuned**: Table 1's pooled policies finetuned
  on the N episodes.

The pooled models and the data are exactly Table 1's stages
(``Builder.planner(seed)``, ``Builder.il(seed, "union" | "heads")``,
``Builder.data``), so ``fewshot`` run in the ``--out`` of ``table1`` reuses
them. Seed ``s`` uses Table 1's seed-``s`` models and an IVD trained with seed
``s``; the N episodes are the same for every seed, so the standard errors are
over training seeds, not over draws of the episodes.

**The N episodes** (``fewshot-data`` stages): ``GenerationConfig(level,
agent, N, split="train", seed)`` with the data stage's seed. Generation is
prefix-stable, so they are the first N episodes of the agent's
``<agent>-train`` stream, and each N's episodes hold every smaller N's.

**Nothing else of the new agent is trained on or selected by.** Validation
comes out of the N episodes, by the library's own rule: the IVD is trained
without ``val_data``, so every 20th of the N (the 1st, 21st, ...:
``ceil(N/20)`` episodes) is held out to pick ``best.pt``
(:func:`ucap.train.loop.open_run`); finetuning mixes the N episodes with the
replayed pooled data and holds out every 20th episode of the mix, at most
``ceil(N/20)`` of the agent's (:mod:`ucap.train.finetune`). The IVD's accuracy is
then *measured* on the data stage's ``<agent>-val`` (as success is measured
on test layouts): what the second panel shows, beside its accuracy on its own
held-out episodes.

**Budgets**, declared and the same for every N, so the curve varies the data
alone:

* the IVD: the run scale's IVD settings (quick: the trainer's 600 steps),
  with its batch cut to the transitions the training episodes are sure to
  hold (every episode has at least ``min_length`` = 4 actions) where those are
  fewer, since a loader with no full batch cannot train;
* finetuning: Table 1's budget (:meth:`ReproducePreset.finetune_steps_for`:
  quick 256,000 windows, 1,000 IL steps or 4,000 planner steps), by
  :func:`ucap.train.finetune.finetune` with its defaults: the pooled model's own
  training data replayed, half of each batch the new agent's. Where the
  training episodes cannot fill half a batch (a planner batch takes one window
  per episode, an IL batch one per transition; below about 34 episodes at
  quick), the new agent's share is what they are sure to fill
  (:func:`new_agent_share`): the library would otherwise refuse to train.
  The quick grid stops at 1,000: N = 5,000, all of ``<agent>-train``, is
  what Table 1's UCAP and finetuned rows train on.

Outputs: ``fewshot.md``, ``fewshot.csv`` (methods x N: mean success over the
held-out agents, mean and standard error over seeds, per-agent means and the
finetuning budget), ``fewshot-ivd.csv`` (the IVD's accuracy against N) and
``fewshot.png`` (success against N on a log axis; IVD accuracy in a second
panel).
"""

from __future__ import annotations

import csv
import textwrap
from pathlib import Path

import numpy as np

from ucap.core.errors import UcapError
from ucap.experiments.figure1 import error_bars, mean_se
from ucap.experiments.graph import ID_AGENTS, Builder, min_actions
from ucap.experiments.stages import Stage, recipe

METHODS = ("UCAP, new IVD only", "UCAP, planner finetuned + new IVD", "IL-CA-Union Finetuned", "IL-CA-AH Finetuned")
#: :func:`ucap.train.loop.open_run` holds out every 20th episode when a run has no validation data.
HELD_OUT_EVERY = 20


def held_out(n: int) -> int:
    """Episodes of N held out for validation (the 1st, 21st, ...)."""
    return -(-n // HELD_OUT_EVERY)


def training_episodes(n: int) -> int:
    return n - held_out(n)


def check_grid(grid) -> tuple[int, ...]:
    """The grid sorted; each N must leave an episode to train on once its validation episodes are out."""
    grid = tuple(sorted(set(int(n) for n in grid)))
    if not grid or grid[0] < 2:
        raise UcapError(f"the few-shot grid {list(grid)} needs N >= 2 episodes everywhere (every 20th of them, "
                        "the first included, is held out for validation)")
    return grid


def episodes_stage(builder: Builder, agent: str, n: int) -> Stage:
    """The agent's first ``n`` training episodes (:meth:`Builder.episodes`)."""
    return builder.episodes(agent, n)


def ivd_stage(builder: Builder, agent: str, n: int, seed: int) -> Stage:
    """The new agent's IVD on its ``n`` episodes: the preset's settings, a batch its transitions fill."""
    from ucap.core.options import default_of
    from ucap.train.ivd import IVDTrainConfig

    train = {**builder.preset.ivd, "seed": seed}
    batch = train.get("batch_size", default_of(IVDTrainConfig, "batch_size"))
    train["batch_size"] = min(batch, min_actions() * training_episodes(n))
    return Stage("fewshot-ivd", {"level": builder.level, "agent": agent, "episodes": n, "train": train,
                                 "device": builder.device},
                 {"episodes": episodes_stage(builder, agent, n), "data": builder.data},
                 label=f"ivd {agent} on {n} episodes (seed {seed})")


def new_agent_share(model: Stage, n: int) -> float:
    """The new agent's share of each finetuning batch of ``model``: the library's default (a planner's
    quarter, an IL policy's half: :data:`ucap.train.finetune.REPLAY_FRACTION`), or, where
    the training windows of ``n`` episodes cannot fill it, the share they surely fill (a planner batch
    takes one window per episode, an IL batch one per transition, and an episode has at least
    ``min_length`` actions). The finetuning loader rounds ``batch * share`` to a number of windows."""
    from ucap.train.finetune import REPLAY_FRACTION

    batch = recipe(model.kind, model.config, model.inputs)["batch_size"]
    windows = training_episodes(n) * (1 if model.kind == "planner" else min_actions())
    return min(1 - REPLAY_FRACTION["planner" if model.kind == "planner" else "il"], windows / batch)


def finetune_stage(builder: Builder, model: Stage, agent: str, n: int) -> Stage:
    """Table 1's finetuning protocol (its budget, replay) on the agent's ``n`` episodes."""
    return Stage("fewshot-finetune", {"level": builder.level, "model": "planner" if model.kind == "planner" else "il",
                                      "agent": agent, "episodes": n, "steps": builder.finetune_steps(model),
                                      "replay_fraction": 1 - new_agent_share(model, n), "device": builder.device},
                 {"model": model, "episodes": episodes_stage(builder, agent, n)},
                 label=f"finetune {model.label} on {n} episodes of {agent}")


def _evaluate(builder: Builder, model: Stage, agents: list[str], ivds: dict[str, Stage] | None = None) -> Stage:
    """:meth:`Builder.evaluate`, with UCAP's IVDs the few-shot ones (``ivds``) instead of Table 1's, which
    are trained on each agent's whole ``<agent>-train``."""
    stage = builder.evaluate(model, agents)
    if ivds is None:
        return stage
    inputs = {**stage.inputs, **{f"ivd:{a}": ivds[a] for a in agents}}
    n = ivds[agents[0]].config["episodes"]
    return Stage(stage.kind, stage.config, inputs, label=f"{stage.label} with IVDs on {n} episodes")


def fewshot_stages(builder: Builder, seeds: int) -> dict:
    """``{"success": {method: {N: [per seed: [evaluations]]}}, "ivd": {N: [per seed: [IVD stages]]}}``."""
    grid, heldout = check_grid(builder.preset.fewshot_grid), builder.heldout_agents
    if not heldout:
        raise UcapError("fewshot measures held-out agents: give at least one with --heldout-agents")
    success = {method: {n: [] for n in grid} for method in METHODS}
    ivd = {n: [] for n in grid}
    for seed in range(seeds):
        planner = builder.planner(seed)
        policies = {"IL-CA-Union Finetuned": builder.il(seed, "union"), "IL-CA-AH Finetuned": builder.il(seed, "heads")}
        for n in grid:
            ivds = {a: ivd_stage(builder, a, n, seed) for a in heldout}
            ivd[n].append(list(ivds.values()))
            success[METHODS[0]][n].append([_evaluate(builder, planner, heldout, ivds)])
            success[METHODS[1]][n].append([_evaluate(builder, finetune_stage(builder, planner, a, n), [a], ivds)
                                           for a in heldout])
            for method, policy in policies.items():
                success[method][n].append([_evaluate(builder, finetune_stage(builder, policy, a, n), [a])
                                           for a in heldout])
    return {"success": success, "ivd": ivd}


def fewshot_targets(plan: dict) -> list[Stage]:
    evaluations = [s for by_n in plan["success"].values() for runs in by_n.values() for run in runs for s in run]
    return evaluations + [s for runs in plan["ivd"].values() for run in runs for s in run]


# --- the outputs ---------------------------------------------------------------------------------

def _by_agent(run: list[Stage], root: Path, key: str | None = None) -> dict[str, float]:
    """One seed's values by agent: success from evaluations (``key`` None), or ``key`` of IVD results."""
    if key is None:
        return {a: float(v) for s in run for a, v in s.result(root).items()}
    return {s.config["agent"]: float(s.result(root)[key]) for s in run}


def _finetuning(run: list[Stage]) -> list[Stage]:
    return [s.inputs["model"] for s in run if s.inputs["model"].kind == "fewshot-finetune"]


def summarize(plan: dict, root: Path) -> tuple[list[dict], list[dict]]:
    """Rows of ``fewshot.csv`` (method x N) and of ``fewshot-ivd.csv`` (N): means and standard errors over
    seeds of the mean over held-out agents, and per-agent means."""
    rows = []
    for method, by_n in plan["success"].items():
        for n, runs in by_n.items():
            per_seed = [_by_agent(run, root) for run in runs]
            mean, se = mean_se([float(np.mean(list(v.values()))) for v in per_seed])
            tuned = [s for run in runs for s in _finetuning(run)]
            row = {"method": method, "episodes": n, "seeds": len(runs), "success": mean, "success_se": se,
                   **{f"success_{a}": float(np.mean([v[a] for v in per_seed])) for a in per_seed[0]}}
            if tuned:
                row.update(finetune_steps=tuned[0].config["steps"],
                           new_agent_share=float(np.mean([1 - s.config["replay_fraction"] for s in tuned])),
                           cpu_minutes=float(np.mean([s.result(root)["cpu_minutes"] for s in tuned])))
            rows.append(row)
    ivd_rows = []
    for n, runs in plan["ivd"].items():
        accuracy = [_by_agent(run, root, "val_accuracy") for run in runs]
        heldout = [_by_agent(run, root, "heldout_accuracy") for run in runs]
        row = {"episodes": n, "heldout_episodes": held_out(n), "seeds": len(runs)}
        for name, values in (("val_accuracy", accuracy), ("heldout_accuracy", heldout)):
            row[name], row[f"{name}_se"] = mean_se([float(np.mean(list(v.values()))) for v in values])
        row.update({f"val_accuracy_{a}": float(np.mean([v[a] for v in accuracy])) for a in accuracy[0]},
                   steps=runs[0][0].result(root)["steps"], batch_size=runs[0][0].config["train"]["batch_size"],
                   cpu_minutes=float(np.mean([s.result(root)["cpu_minutes"] for run in runs for s in run])))
        ivd_rows.append(row)
    return rows, ivd_rows


def fewshot_title(builder: Builder, preset: str, seeds: int) -> str:
    pooled = "" if builder.train_agents == ID_AGENTS else f"; training agents {', '.join(builder.train_agents)}"
    return (f"Few-shot: success against the new agent's episodes ({builder.level}, preset {preset}, {seeds} "
            f"seed(s), {builder.preset.episodes} test episodes per agent, held-out agents "
            f"{', '.join(builder.heldout_agents)}{pooled})")


def _fmt(mean: float, se: float | None) -> str:
    return f"{mean:.3f} ({se:.3f})" if se is not None else f"{mean:.3f}"


def write_fewshot(rows: list[dict], ivd_rows: list[dict], out: Path, title: str) -> list[Path]:
    """``fewshot.md``, ``fewshot.csv``, ``fewshot-ivd.csv`` and ``fewshot.png``."""
    out.mkdir(parents=True, exist_ok=True)
    grid = [r["episodes"] for r in ivd_rows]
    md = [f"# {title}", "", "| method | " + " | ".join(f"N = {n:,}" for n in grid) + " |",
          "|---|" + "---|" * len(grid)]
    for method in dict.fromkeys(r["method"] for r in rows):
        cells = {r["episodes"]: _fmt(r["success"], r["success_se"]) for r in rows if r["method"] == method}
        md.append(f"| {method} | " + " | ".join(cells[n] for n in grid) + " |")
    md.append("| new IVD: accuracy on `<agent>-val` | "
              + " | ".join(_fmt(r["val_accuracy"], r["val_accuracy_se"]) for r in ivd_rows) + " |")
    steps = " and ".join(f"{r['finetune_steps']:,} steps ({r['method']})" for r in rows
                         if "finetune_steps" in r and r["episodes"] == grid[0])
    md += ["", "Test success of the held-out agents (mean over them; standard error over seeds, none with one "
               "seed) against N, the new agent's episodes; every 20th of the N (the first included) is held out "
               "for validation, and no other episode of the agent is trained on or selected by. Finetuning: "
               f"{steps} for every N, half of each batch replayed pooled data (the new agent's share is "
               "smaller where its episodes cannot fill half a batch: `new_agent_share` in fewshot.csv). The IVD's "
               "accuracy is measured on the agent's validation dataset (fewshot-ivd.csv)."]
    (out / "fewshot.md").write_text("\n".join(md) + "\n")
    agents = [k.removeprefix("success_") for k in rows[0] if k.startswith("success_") and k != "success_se"]
    with open(out / "fewshot.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, ["method", "episodes", "seeds", "success", "success_se",
                                    *(f"success_{a}" for a in agents), "finetune_steps", "new_agent_share",
                                    "cpu_minutes"])
        writer.writeheader()
        writer.writerows(rows)
    with open(out / "fewshot-ivd.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, ["episodes", "heldout_episodes", "seeds", "val_accuracy", "val_accuracy_se",
                                    *(f"val_accuracy_{a}" for a in agents), "heldout_accuracy",
                                    "heldout_accuracy_se", "steps", "batch_size", "cpu_minutes"])
        writer.writeheader()
        writer.writerows(ivd_rows)
    _plot(rows, ivd_rows, out / "fewshot.png", title)
    return [out / "fewshot.md", out / "fewshot.csv", out / "fewshot-ivd.csv", out / "fewshot.png"]


def _plot(rows: list[dict], ivd_rows: list[dict], path: Path, title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4.5), gridspec_kw={"width_ratios": [3, 2]})
    for method in dict.fromkeys(r["method"] for r in rows):
        mine = [r for r in rows if r["method"] == method]
        left.errorbar([r["episodes"] for r in mine], [r["success"] for r in mine],
                      yerr=error_bars([r["success_se"] for r in mine]), marker="o", capsize=3, label=method)
    left.set_ylabel("test success, held-out agents")
    left.legend(fontsize=8)
    n = [r["episodes"] for r in ivd_rows]
    right.errorbar(n, [r["val_accuracy"] for r in ivd_rows], yerr=error_bars([r["val_accuracy_se"] for r in ivd_rows]),
                   marker="o", capsize=3, label="on <agent>-val")
    right.errorbar(n, [r["heldout_accuracy"] for r in ivd_rows],
                   yerr=error_bars([r["heldout_accuracy_se"] for r in ivd_rows]), marker=".", capsize=3, linestyle="--",
                   label="on its held-out 1/20 of N (chose best.pt)")
    right.set_ylabel("new IVD accuracy")
    right.legend(fontsize=8)
    for ax in (left, right):
        ax.set_xscale("log")
        ax.set_xticks(n, [f"{k:,}" for k in n])
        ax.set_xticks([], minor=True)
        ax.set_ylim(0, 1.02)
        ax.set_xlabel("episodes of the new agent (N)")
    fig.suptitle(textwrap.fill(title, 110), fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
