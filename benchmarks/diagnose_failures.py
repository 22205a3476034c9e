"""Why does a method fail? Per-step progress toward the target and wrong-object visits.

Runs the evaluation harness's episodes (the shared test seeds, the level's step
budget) for one agent with a UCAP planner + IVDs or an IL policy and measures,
with the shortest-path expert as the yardstick:

* for every step, how the expert's remaining distance to the target changed
  (-1 is an optimal step; 0 a wasted one; +1/+2 a step away);
* for every failed episode, whether the agent came to face an object that is
  not a target ("went to a wrong object") and whether it ever came within one
  action of a target.

A method that understands the instruction but plans poorly wanders near the
target; one that does not ground the instruction walks to the wrong object.

    python benchmarks/diagnose_failures.py --planner q30/planner-efficient/snapshot-30min.pt --ivd runs/ivd
    python benchmarks/diagnose_failures.py --policy runs/il-u
"""

from __future__ import annotations

import argparse
import collections

import numpy as np

from ucap.data.seeds import split_seeds
from ucap.embodiments import get_embodiment
from ucap.envs import get_level, make_env
from ucap.expert import shortest_plan
from ucap.methods import INFERENCE_PRESETS, InferenceConfig, build_method
from ucap.options import add_options, explicit

OBJECT_TYPES = ("ball", "box", "key")


def object_cells(env) -> list[tuple[int, int]]:
    base = env.unwrapped
    return [(x, y) for x in range(base.width) for y in range(base.height)
            if (c := base.grid.get(x, y)) is not None and c.type in OBJECT_TYPES]


def distances(env, cells) -> np.ndarray:
    """Expert actions from the current state to face each cell (0 when facing it)."""
    base = env.unwrapped
    image = base.gen_obs()["image"]
    out = []
    for cell in cells:
        plan = shortest_plan(image, base.agent_pos, base.agent_dir, [cell], base.embodiment)
        out.append(len(plan) if plan is not None else np.inf)
    return np.array(out, dtype=float)


def diagnose(level, agent, make_controller, episodes: int, seed: int = 0) -> dict:
    spec, emb = get_level(level), get_embodiment(agent)
    seeds = split_seeds(spec, "test", episodes, root=seed)
    envs = [make_env(spec, emb) for _ in seeds]
    obs = [env.reset(seed=s)[0] for env, s in zip(envs, seeds)]
    controller = make_controller()
    controller.begin(envs, obs)
    cells = [object_cells(env) for env in envs]
    is_target = [np.array([c in {tuple(t) for t in env.unwrapped.target_cells} for c in cs]) for env, cs in
                 zip(envs, cells)]
    dist = [distances(env, cs) for env, cs in zip(envs, cells)]
    closest = [d.copy() for d in dist]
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
            d = distances(envs[i], cells[i])
            steps[int(np.clip(d[is_target[i]].min() - dist[i][is_target[i]].min(), -1, 2))] += 1
            dist[i], closest[i] = d, np.minimum(closest[i], d)
    failed = np.flatnonzero(~success)
    wrong = [bool((closest[i][~is_target[i]] == 0).any()) for i in failed]
    near = [bool(closest[i][is_target[i]].min() <= 1) for i in failed]
    total = sum(steps.values())
    return {"agent": emb.name, "episodes": episodes, "success_rate": float(success.mean()),
            "step_distance_change": {str(k): steps[k] / total for k in sorted(steps)},
            "failures": len(failed),
            "failures_at_a_wrong_object": float(np.mean(wrong)) if len(failed) else 0.0,
            "failures_within_one_action_of_target": float(np.mean(near)) if len(failed) else 0.0}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--level", default="goto-distractor")
    parser.add_argument("--agents", default="standard")
    parser.add_argument("--planner")
    parser.add_argument("--ivd")
    parser.add_argument("--policy")
    parser.add_argument("--inference", choices=tuple(INFERENCE_PRESETS), default="efficient")
    add_options(parser, InferenceConfig)
    parser.add_argument("--episodes", type=int, default=256)
    args = parser.parse_args()
    method = build_method(args.level, planner=args.planner, ivd=args.ivd, policy=args.policy,
                          inference=INFERENCE_PRESETS[args.inference].with_overrides(**explicit(args, InferenceConfig)))
    for agent in args.agents.split(","):
        r = diagnose(args.level, agent, method.make, args.episodes)
        change = ", ".join(f"{k}: {v:.2f}" for k, v in r["step_distance_change"].items())
        print(f"{method.name} {r['agent']}: success {r['success_rate']:.3f} ({args.episodes} episodes); steps by "
              f"change in distance to the target {{{change}}}; of {r['failures']} failures "
              f"{r['failures_at_a_wrong_object']:.2f} faced a wrong object, "
              f"{r['failures_within_one_action_of_target']:.2f} came within one action of a target")


if __name__ == "__main__":
    main()
