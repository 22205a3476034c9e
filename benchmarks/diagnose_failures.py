"""Why does a method fail? Per-step progress toward the target, and how each failed episode ended.

Runs the evaluation harness's episodes (validation layouts by default, --split test to report,
with the level's step budget) for one agent with a UCAP planner + IVDs or an
IL policy and measures, with the shortest-path expert as the yardstick:

* for every step, how the expert's remaining distance to the target changed
  (-1 is an optimal step; 0 a wasted one; +1/+2 a step away);
* for every failed episode, whether the agent ever faced an object that is not
  a target ("faced a wrong object") and whether it ever came within one
  action of a target;
* how every failed episode ended, judged on its last ``window`` steps (the
  first that applies): ``at a closed door`` (facing a closed door for half
  of them or more), ``at a wrong object`` (facing a non-target object for
  half of them or more), ``stuck, turning`` / ``stuck, moving into a wall``
  / ``stuck, interacting`` (it never left its cell, and most of its actions
  were turns / moves that did not move / pickup, drop, toggle or done),
  ``back and forth`` (between two cells), ``heading to the target`` (the
  target came at least window/2 actions closer: it was on its way when the
  budget ran out), or ``wandering`` (none of these).

A method that understands the instruction but plans poorly wanders near the
target; one that does not ground the instruction walks to the wrong object;
one that has not learned to act gets stuck in a cell.

    python benchmarks/diagnose_failures.py --planner q30/planner-efficient/snapshot-30min.pt --ivd runs/ivd
    python benchmarks/diagnose_failures.py --policy runs/il-u
    python benchmarks/diagnose_failures.py --level goto-distractor-large --policy runs/maze-il-sa --split val
"""

from __future__ import annotations

import argparse
import collections
import json

import numpy as np

from ucap.act.methods import INFERENCE_PRESETS, InferenceConfig, build_method, get_inference
from ucap.core.embodiments import PRIMITIVES, get_embodiment
from ucap.core.options import add_options, explicit
from ucap.world.envs import get_level, make_env
from ucap.world.expert import shortest_plan
from ucap.world.seeds import split_seeds

OBJECT_TYPES = ("ball", "box", "key")
ENDINGS = ("at a closed door", "at a wrong object", "stuck, turning", "stuck, moving into a wall", "stuck, interacting",
           "back and forth", "heading to the target", "wandering")


def target_distance(env) -> float:
    """Expert actions from the current state to face a target (0 when facing one)."""
    base = env.unwrapped
    plan = shortest_plan(base.gen_obs()["image"], base.agent_pos, base.agent_dir, base.target_cells,
                         base.embodiment)
    return float(len(plan)) if plan is not None else np.inf


def facing(env) -> str:
    """What the agent faces: ``target``, ``object`` (a wrong one), ``closed door`` or ``other``."""
    base = env.unwrapped
    front = tuple(int(v) for v in base.front_pos)
    if not (0 <= front[0] < base.width and 0 <= front[1] < base.height):
        return "other"
    cell = base.grid.get(*front)
    if cell is None:
        return "other"
    if cell.type == "door" and not cell.is_open:
        return "closed door"
    if cell.type in OBJECT_TYPES:
        return "target" if front in {tuple(t) for t in base.target_cells} else "object"
    return "other"


def trace_step(env, distance: float, action: int | None = None) -> dict:
    """What :func:`ending` reads of one step: where the agent stands, what it faces, its distance to a target
    and the kind of action that led there (none at the start)."""
    step = {"pos": tuple(int(v) for v in env.unwrapped.agent_pos), "facing": facing(env), "distance": distance}
    if action is not None:
        step["action"] = action_kind(action)
    return step


def action_kind(primitive: int) -> str:
    p = PRIMITIVES[primitive]
    return "move" if p.move is not None else "turn" if p.turn or p.face is not None else "interaction"


def ending(trace: list[dict], window: int) -> str:
    """How a failed episode ended, from its last ``window`` steps (see the module docstring)."""
    last = trace[-window:]
    faced = collections.Counter(step["facing"] for step in last)
    if faced["closed door"] * 2 >= len(last):
        return "at a closed door"
    if faced["object"] * 2 >= len(last):
        return "at a wrong object"
    cells = {step["pos"] for step in last}
    if len(cells) == 1:
        kinds = collections.Counter(step.get("action", "interaction") for step in last)
        kind = max(("turn", "move", "interaction"), key=lambda k: kinds[k])
        return {"turn": "stuck, turning", "move": "stuck, moving into a wall", "interaction": "stuck, interacting"}[kind]
    if len(cells) == 2:
        return "back and forth"
    before = trace[-window - 1]["distance"] if len(trace) > window else trace[0]["distance"]
    if before - last[-1]["distance"] >= window / 2:
        return "heading to the target"
    return "wandering"


def diagnose(level, agent, make_controller, episodes: int, split: str = "test", seed: int = 0,
             window: int | None = None) -> dict:
    spec, emb = get_level(level), get_embodiment(agent)
    window = window or max(4, spec.eval_steps // 10)
    seeds = split_seeds(spec, split, episodes, root=seed)
    envs = [make_env(spec, emb) for _ in seeds]
    obs = [env.reset(seed=s)[0] for env, s in zip(envs, seeds)]
    controller = make_controller()
    controller.begin(envs, obs)
    start = [target_distance(env) for env in envs]
    traces = [[trace_step(env, d)] for env, d in zip(envs, start)]
    active, success = np.ones(len(envs), bool), np.zeros(len(envs), bool)
    steps = collections.Counter()
    for _ in range(spec.eval_steps):
        if not active.any():
            break
        actions = controller.act(envs, obs, active)
        for i in np.flatnonzero(active):
            obs[i], _, terminated, truncated, info = envs[i].step(int(actions[i]))
            if terminated or truncated:
                active[i], success[i] = False, info["success"]
                if success[i]:
                    steps[-1] += 1  # the step that reached the target
                continue
            d = target_distance(envs[i])
            steps[int(np.clip(d - traces[i][-1]["distance"], -1, 2))] += 1
            traces[i].append(trace_step(envs[i], d, int(actions[i])))
    failed = np.flatnonzero(~success)
    endings = collections.Counter(ending(traces[i], window) for i in failed)
    total = sum(steps.values())

    def share(values) -> float:
        return float(np.mean(values)) if len(failed) else 0.0

    return {"agent": emb.name, "split": split, "episodes": episodes, "success_rate": float(success.mean()),
            "step_distance_change": {str(k): steps[k] / total for k in sorted(steps)},
            "failures": len(failed), "window": window,
            "failures_at_a_wrong_object": share([any(s["facing"] == "object" for s in traces[i]) for i in failed]),
            "failures_within_one_action_of_target": share([min(s["distance"] for s in traces[i]) <= 1
                                                           for i in failed]),
            "failure_endings": {e: endings[e] / len(failed) if len(failed) else 0.0 for e in ENDINGS},
            "expert_length": {"all": float(np.mean(start)),
                              "failed": float(np.mean([start[i] for i in failed])) if len(failed) else 0.0}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--level", default="goto-distractor")
    parser.add_argument("--agents", default="standard")
    parser.add_argument("--planner")
    parser.add_argument("--ivd")
    parser.add_argument("--policy")
    parser.add_argument("--expert", action="store_true", help="the shortest-path expert (a check: no failures)")
    parser.add_argument("--inference", choices=tuple(INFERENCE_PRESETS), default="efficient")
    add_options(parser, InferenceConfig)
    parser.add_argument("--episodes", type=int, default=256)
    parser.add_argument("--split", choices=("val", "test"), default="val",
                        help="layouts: val (the default: diagnoses inform choices) or test (to report)")
    parser.add_argument("--window", type=int, help="steps that judge how a failure ended (default: the level's "
                                                   "step budget / 10, at least 4)")
    parser.add_argument("--json", help="also write every agent's report to this file")
    args = parser.parse_args()
    inference = get_inference(args.inference, args.level).with_overrides(**explicit(args, InferenceConfig))
    method = build_method(args.level, planner=args.planner, ivd=args.ivd, policy=args.policy, expert=args.expert,
                          inference=inference)
    reports = []
    for agent in args.agents.split(","):
        r = diagnose(args.level, agent, method.make, args.episodes, args.split, window=args.window)
        reports.append(r)
        change = ", ".join(f"{k}: {v:.2f}" for k, v in r["step_distance_change"].items())
        ends = ", ".join(f"{k} {v:.2f}" for k, v in r["failure_endings"].items())
        print(f"{method.name} {r['agent']}: success {r['success_rate']:.3f} ({args.episodes} {args.split} episodes, "
              f"expert length {r['expert_length']['all']:.1f}, of the failed {r['expert_length']['failed']:.1f}); "
              f"steps by change in distance to the target {{{change}}}; of {r['failures']} failures "
              f"{r['failures_at_a_wrong_object']:.2f} faced a wrong object, "
              f"{r['failures_within_one_action_of_target']:.2f} came within one action of a target; "
              f"they ended (last {r['window']} steps): {ends}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(reports, f, indent=2)


if __name__ == "__main__":
    main()
