"""One evaluation harness for every method: same layouts, same budget, same metrics.

For each agent, ``episodes`` environments are reset with the first seeds of
the shared evaluation stream (:func:`ucap.world.seeds.split_seeds`: layouts
whose content hashes into the test split, or into the val split for tuning,
so never seen in any training set) and
stepped together for at most ``budget`` steps (18 on the 8x8 levels, 102 in
the maze: the reference's effective budgets). An environment that succeeds
or times out stops stepping (the reference keeps stepping finished ones).

Results per agent: success rate and its standard error, mean reward, mean
steps to success, and for planning agents the plan diagnostics of
:mod:`ucap.act.snap`; plus the mean over agents.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

from ucap.core import __version__
from ucap.core.embodiments import get_embodiment
from ucap.core.errors import UcapError
from ucap.world.envs import get_level, make_env
from ucap.world.seeds import split_seeds


def evaluate_agent(level, agent, controller, seeds: list[int], budget: int, progress=None) -> dict:
    """Run ``controller`` on one env per seed for ``agent``; the agent's metrics."""
    spec, emb = get_level(level), get_embodiment(agent)
    envs = [make_env(spec, emb) for _ in seeds]
    obs = [env.reset(seed=s)[0] for env, s in zip(envs, seeds)]
    controller.begin(envs, obs)
    active = np.ones(len(envs), dtype=bool)
    success = np.zeros(len(envs), dtype=bool)
    reward = np.zeros(len(envs))
    steps = np.zeros(len(envs), dtype=int)
    for _ in range(budget):
        if not active.any():
            break
        actions = controller.act(envs, obs, active)
        for i in np.flatnonzero(active):
            obs[i], r, terminated, truncated, info = envs[i].step(int(actions[i]))
            steps[i] += 1
            reward[i] += r
            if terminated or truncated:
                active[i] = False
                success[i] = info["success"]
        if progress is not None:
            progress(1)
    n = len(seeds)
    p = float(success.mean())
    result = {"episodes": n, "success_rate": p, "stderr": math.sqrt(p * (1 - p) / n) if n else 0.0,
              "mean_reward": float(reward.mean()),
              "mean_steps_to_success": float(steps[success].mean()) if success.any() else None}
    if controller.diagnostics is not None:
        result["plan_diagnostics"] = controller.diagnostics.rates()
    return result


#: Layouts a method is evaluated on: ``val`` for every tuning decision, ``test`` for reported numbers.
EVAL_SPLITS = ("val", "test")


def evaluate(level, agents, make_controller, method: str, episodes: int = 512, budget: int | None = None,
             seed: int = 0, config: dict | None = None, progress=None, split: str = "test") -> dict:
    """Evaluate a method on every agent; the JSON-ready report.

    ``make_controller()`` returns a fresh controller per agent (so plan
    diagnostics are per agent). ``split`` picks the layouts: ``test`` (what
    tables report) or ``val`` (for choosing options, budgets and NFE without
    looking at the test layouts); neither is ever in a training set.
    """
    if split not in EVAL_SPLITS:
        raise UcapError(f"unknown evaluation split {split!r}; choose from {', '.join(EVAL_SPLITS)}")
    spec = get_level(level)
    budget = budget or spec.eval_steps
    seeds = split_seeds(spec, split, episodes, root=seed)
    started = time.perf_counter()
    results = {}
    for agent in agents:
        emb = get_embodiment(agent)
        results[emb.name] = evaluate_agent(spec, emb, make_controller(), seeds, budget, progress)
    rates = [r["success_rate"] for r in results.values()]
    return {
        "level": spec.name, "method": method,
        "results": results,
        "aggregate": {"agents": len(rates), "mean_success_rate": float(np.mean(rates)),
                      "stderr_over_agents": float(np.std(rates, ddof=1) / math.sqrt(len(rates))) if len(rates) > 1
                      else 0.0},
        "config": {"episodes_per_agent": episodes, "budget": budget, "split": split, "seed_root": seed,
                   "first_seeds": seeds[:3], "ucap_version": __version__, **(config or {})},
        "seconds": time.perf_counter() - started,
    }


#: The marker of an evaluation report: only a file holding it, with its digest intact, is one.
REPORT_FORMAT = "ucap-evaluation-report"


def write_report(report: dict, path: str | Path) -> Path:
    """``report`` as JSON, marked :data:`REPORT_FORMAT` and sealed (:mod:`ucap.core.digests`), atomically."""
    from ucap.core.digests import write_json_atomic

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_json_atomic(path, {"format": REPORT_FORMAT, **report}, indent=2)


def is_report(path: str | Path) -> bool:
    """Whether ``path`` holds an evaluation report ucap wrote (what ``evaluate --out --force`` may replace): its
    marker and its digest, never the keys a file of the user's may have too."""
    from ucap.core.digests import DIGEST, check_sealed

    try:
        report = json.loads(Path(path).read_text())
        return isinstance(report, dict) and report.get("format") == REPORT_FORMAT and DIGEST in report \
            and check_sealed(report, path)
    except (OSError, ValueError, UcapError):
        return False
