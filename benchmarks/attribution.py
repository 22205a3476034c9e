"""Where UCAP loses the episodes the oracle ceiling wins: each one blamed on the stage that lost it (issue 53).

    python benchmarks/attribution.py [--planner pretrained:goto-distractor] [--ivd PLANNER's] [--dynamics-model DIR]
        [--agents train,validation] [--split val] [--episodes 64] [--labeller auto|ivd|dynamics]
        [--inference efficient|reference] [--set snap=reach_cell,candidates=8,choose=grounded,...]
        [--csv attribution.csv] [--json attribution.json]

For each agent, on the same episodes (the harness's seeds and budget: ``ucap evaluate --split``), three
controllers run: UCAP (the default inference, or ``--inference`` with ``--set`` overrides, traced by
:class:`ucap.act.trace.Tracer`; with ``execute`` above 1 only each plan's first step is traced), the learned
ceiling (``--learned-path``: learned grounding + the shortest path on the learned dynamics) and the oracle
ceiling (``--grounded-path``: the same on the true dynamics). Every episode UCAP loses and the oracle wins
is blamed on one stage by :func:`ucap.act.trace.classify` (plan, snap, dynamics, ivd, budget; its module
docstring gives the rule). The CSV has one line per agent: the three success rates, the counts and shares
of the lost episodes per stage, the steps those episodes wasted per stage, and how many were still
walking toward the goal when the budget ended.

Agents: groups ``train`` (0-5), ``test`` (6-7), ``validation`` (the validation embodiments), ``zeroshot``
(reverser, backstrafer, wsad_diagonal), or names. ``--labeller auto`` labels with the agent's IVD where
the IVDs have one, else with the learned dynamics' own action for the chain's frame (``dynamics``: a
reading of the other stages where no IVD exists; the CSV's ``labeller`` column says which; that row is not
UCAP). Choices are made on ``--split val``; ``--split test`` is a reading, for agents 6-7 and the zero-shot
ones.
"""

from __future__ import annotations

import argparse
import csv
import json
import time
from collections import Counter
from itertools import groupby
from dataclasses import replace

import numpy as np

from ucap.act.ceiling import LearnedPathController
from ucap.act.ceiling import GroundedPathController
from ucap.act.methods import build_method, get_inference
from ucap.act.label import DynamicsLabeller
from ucap.act.trace import STAGES, Tracer, classify
from ucap.core.embodiments import IN_DISTRIBUTION, OUT_OF_DISTRIBUTION, get_embodiment
from ucap.core.grid import DONE
from ucap.world.envs import get_level, make_env
from ucap.world.seeds import split_seeds

BLAMED = STAGES  # plan, snap, dynamics, ivd, budget, unexplained
#: What the JSON keeps of a lost episode's first wasted step (--traces keeps every step's whole record).
WASTED_FIELDS = ("distance", "plan_end_distance", "plan_detour", "plan_valid", "plan_end_faces", "grounding_moved",
                 "snap_found", "needed", "believed", "action", "next_distance")


def agent_groups(level: str, spec: str) -> list[tuple[str, str]]:
    """``[(group, agent name)]`` of a comma list of groups and names."""
    from ucap.experiments.validation import validation_embodiments
    from ucap.experiments.zeroshot import new_agents

    groups = {"train": lambda: [get_embodiment(a).name for a in IN_DISTRIBUTION],
              "test": lambda: [get_embodiment(a).name for a in OUT_OF_DISTRIBUTION],
              "validation": lambda: [e.name for e in validation_embodiments(level)],
              "zeroshot": new_agents}
    out = []
    for item in filter(None, spec.split(",")):
        out += [(item, name) for name in groups[item]()] if item in groups else [("named", get_embodiment(item).name)]
    return out


def run(level, agent, controller, seeds, budget: int, tracer: Tracer | None = None) -> np.ndarray:
    """Per-episode success of ``controller`` (as :func:`ucap.eval.evaluate.evaluate_agent` steps it), the
    tracer fed with every step."""
    spec, emb = get_level(level), get_embodiment(agent)
    envs = [make_env(spec, emb) for _ in seeds]
    obs = [env.reset(seed=s)[0] for env, s in zip(envs, seeds)]
    controller.begin(envs, obs)
    if tracer is not None:
        tracer.begin(envs, obs)
    active = np.ones(len(envs), dtype=bool)
    success = np.zeros(len(envs), dtype=bool)
    for _ in range(budget):
        if not active.any():
            break
        actions = controller.act(envs, obs, active)
        for i in np.flatnonzero(active):
            obs[i], _, terminated, truncated, info = envs[i].step(int(actions[i]))
            if tracer is not None:
                tracer.after_step(i, obs[i]["image"], emb)
            if terminated or truncated:
                active[i] = False
                success[i] = info["success"]
    return success


def attribute(level, group, agent, ucap, seeds, budget, labeller: str) -> tuple[dict, list[dict]]:
    """One agent's CSV line and the verdicts of its lost episodes (the ceilings on UCAP's own planner and
    dynamics)."""
    emb = get_embodiment(agent)
    controller = ucap.make()
    planner = controller.source.planner
    has_ivd = emb.id in controller.ivds  # (a universal IVD labels every agent)
    used = "dynamics" if labeller == "dynamics" or (labeller == "auto" and not has_ivd) else "ivd"
    if used == "dynamics":
        controller.ivds = {emb.id: DynamicsLabeller(emb, controller.dynamics)}
    tracer = Tracer(controller)
    started = time.perf_counter()
    won = run(level, agent, controller, seeds, budget, tracer)
    ucap_seconds = time.perf_counter() - started  # UCAP and its tracer only, not the ceilings
    learned = run(level, agent, LearnedPathController(planner, controller.dynamics), seeds, budget)
    oracle = run(level, agent, GroundedPathController(planner), seeds, budget)
    verdicts, blamed, waste, walking = [], Counter(), Counter(), 0
    steps = [r for records in tracer.records for r in records if "progress" in r]
    for e, (records, w, o) in enumerate(zip(tracer.records, won, oracle)):
        if w or not o:
            continue
        verdict = classify(records, bool(w))
        blamed[verdict["stage"]] += 1
        waste.update(verdict["waste_by_stage"])
        walking += verdict["ended_progressing"]
        first = records[verdict["first_wasted_step"]] if verdict["first_wasted_step"] is not None else {}
        cells = [tuple(r["pose"][:2]) for r in records]
        verdict["in_place"] = max((len(list(run)) for _, run in groupby(cells)), default=0)  # longest stay in a cell
        verdicts.append({"agent": agent, "episode": e, "seed": seeds[e], **verdict,
                         "first_wasted": {k: first[k] for k in WASTED_FIELDS if k in first},
                         "steps": records})
    lost = sum(blamed.values())
    row = {"agent": agent, "group": group, "labeller": used, "episodes": len(seeds),
           "ucap": float(won.mean()), "learned_path": float(learned.mean()), "oracle": float(oracle.mean()),
           "lost": lost, "ucap_lost_oracle_lost": int(((~won) & (~oracle)).sum()),
           "ucap_won_oracle_lost": int((won & ~oracle).sum())}
    row.update({s: blamed[s] for s in BLAMED})
    row.update({f"{s}_share": round(blamed[s] / lost, 3) if lost else 0.0 for s in BLAMED})
    row.update({f"{s}_wasted_steps": waste[s] for s in BLAMED if s != "budget"})
    errors = Counter(r["error"] for r in steps)
    row.update(lost_still_walking=walking, lost_in_place_4=sum(v["in_place"] >= 4 for v in verdicts),
               steps_traced=len(steps),
               steps_wasted=sum(not r["progress"] for r in steps),
               **{f"{s}_errors_all_steps": errors[s] for s in ("plan", "snap", "dynamics", "ivd")},
               unexplained_wasted_all_steps=sum(not r["progress"] and r["error"] is None for r in steps),
               executed_mispredicted=sum(not r["dynamics_right"] for r in steps),
               ucap_seconds_per_episode=round(ucap_seconds / len(seeds), 4),
               seconds=round(time.perf_counter() - started, 1))
    return row, verdicts


def _overrides(spec: str) -> dict:
    """``field=value,...`` -> InferenceConfig overrides (``none`` is None for nfe and execute)."""
    from dataclasses import fields

    from ucap.act.methods import InferenceConfig

    types = {f.name: str(f.type) for f in fields(InferenceConfig)}
    out = {}
    for item in filter(None, spec.split(",")):
        key, value = item.split("=")
        out[key] = None if value == "none" and key in ("nfe", "execute") else (
            int(value) if "int" in types[key] and value.isdigit() else value)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--planner", default="pretrained:goto-distractor")
    parser.add_argument("--ivd", help="IVDs (default: the planner's pretrained set), comma-separated")
    parser.add_argument("--dynamics-model", help="the learned dynamics (default: as `ucap evaluate` finds it)")
    parser.add_argument("--level", default="goto-distractor")
    parser.add_argument("--agents", default="train,validation", help="groups (train, test, validation, zeroshot) "
                                                                     "or agent names, comma-separated")
    parser.add_argument("--split", choices=("val", "test"), default="val")
    parser.add_argument("--episodes", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0, help="the harness's seed root (`ucap evaluate --seed`)")
    parser.add_argument("--labeller", choices=("auto", "ivd", "dynamics"), default="auto")
    parser.add_argument("--inference", default="efficient", help="UCAP's inference preset (efficient: the "
                                                                 "default; reference: the paper's protocol)")
    parser.add_argument("--set", default="", help="InferenceConfig overrides of the preset, field=value,... "
                                                  "(e.g. snap=reach_cell,candidates=8,choose=grounded)")
    parser.add_argument("--csv", help="write the per-agent table here")
    parser.add_argument("--json", help="write the table, the reasons and every lost episode's verdict here")
    parser.add_argument("--traces", help="write every lost episode's whole trace here (JSON)")
    args = parser.parse_args()
    agents = agent_groups(args.level, args.agents)
    inference = replace(get_inference(args.inference, args.level), **_overrides(args.set))
    ucap = build_method(args.level, planner=args.planner, ivd=args.ivd.split(",") if args.ivd else None,
                        dynamics_model=args.dynamics_model, inference=inference, seed=0)
    ucap.note_unknown_actions([get_embodiment(a) for _, a in agents])
    spec = get_level(args.level)
    seeds = split_seeds(spec, args.split, args.episodes, root=args.seed)
    print(f"{spec.name}, {args.split} layouts, {args.episodes} episodes per agent, budget {spec.eval_steps}, "
          f"planner {args.planner}, inference {ucap.config['inference']}", flush=True)
    rows, verdicts, reasons = [], [], {}
    for group, agent in agents:
        row, lost = attribute(spec.name, group, agent, ucap, seeds, spec.eval_steps, args.labeller)
        rows.append(row)
        verdicts += lost
        row_reasons = Counter(f"{v['stage']}: {v['why']}" + (f"; its end faces {v['first_wasted']['plan_end_faces']}"
                                                             if v["stage"] == "plan" else "") for v in lost)
        reasons[agent] = dict(row_reasons.most_common())
        print(f"  {agent:<22} {row['labeller']:<8} ucap {row['ucap']:.3f}  learned-path {row['learned_path']:.3f}  "
              f"oracle {row['oracle']:.3f}  lost {row['lost']}: " +
              ", ".join(f"{s} {row[s]}" for s in BLAMED if row[s]) + f"  ({row['seconds']:.0f} s)", flush=True)
    command = "python benchmarks/attribution.py " + " ".join(
        f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items()
        if v not in (None, "") and k not in ("csv", "json", "traces"))
    if args.csv:
        with open(args.csv, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
    for agent, counted in reasons.items():
        for reason, n in counted.items():
            print(f"  {agent:<22} {n:>3}  {reason}")
    head = {"command": command, "level": spec.name, "split": args.split, "episodes": args.episodes,
            "inference": ucap.config["inference"], "rows": rows, "reasons": reasons}
    for path, lost in ((args.json, [{k: v for k, v in e.items() if k != "steps"} for e in verdicts]),
                       (args.traces, verdicts)):
        if path:
            with open(path, "w") as f:
                json.dump({**head, "lost": lost}, f, indent=1, default=str)


if __name__ == "__main__":
    main()
