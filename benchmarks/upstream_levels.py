"""The shipped agents on minigrid's own BabyAI GoTo levels, run as a user runs them.

    python benchmarks/upstream_levels.py [--episodes 50] [--out docs/upstream]

For every ``BabyAI-GoTo*`` level registered by minigrid, and every shipped set
(``pretrained:goto-distractor``, 8x8; ``pretrained:goto-distractor-large``, the
19x19 maze), the UCAP agent and the IL policy of the standard agent (minigrid's
own 7 actions) play ``--episodes`` seeds in a plain loop::

    env = FullyObsWrapper(gymnasium.make(level))   # or gymnasium.make(level): the raw 7x7 view (--views raw)
    obs, _ = env.reset(seed=seed); agent.reset()
    while not done: obs, reward, terminated, truncated, _ = env.step(agent.act(obs))

up to the level's own ``max_steps``. A level a set cannot take (another grid
size, an instruction that is not one GoTo) is listed with the reason, as
``act`` gives it. Writes ``OUT.csv`` and ``OUT.md``; ``--sets`` measures some sets
and keeps the other sets' rows of an earlier ``OUT.csv``.
"""

from __future__ import annotations

import argparse
import csv
import subprocess
import statistics
from pathlib import Path

import gymnasium
import minigrid  # noqa: F401  (registers the BabyAI levels)
import numpy as np
from minigrid.wrappers import FullyObsWrapper

import ucap
from ucap.core.errors import UcapError

SETS = ("pretrained:goto-distractor", "pretrained:goto-distractor-large")
FIELDS = ("level", "grid", "objects", "set", "method", "view", "episodes", "success", "mean_steps", "taken", "reason",
          "commit")
#: What the agent is given: ``full`` (``FullyObsWrapper``'s grid) or ``raw`` (minigrid's own 7x7 view, no wrapper).
VIEWS = ("full", "raw")


def upstream_levels() -> list[str]:
    return sorted(name for name in gymnasium.registry if name.startswith("BabyAI-GoTo"))


def objects(image: np.ndarray) -> int:
    """Balls, boxes and keys on the grid (doors are part of the layout)."""
    return int(np.isin(image[..., 0], (5, 6, 7)).sum())


def make(level: str, view: str):
    return FullyObsWrapper(gymnasium.make(level)) if view == "full" else gymnasium.make(level)


def play(level: str, agent, episodes: int, view: str = "full") -> dict:
    """Success rate and mean steps of the won episodes, over seeds 0..episodes-1 (timing is
    ``benchmarks/act_latency.py``'s, on an idle machine)."""
    env = make(level, view)
    wins, steps = 0, []
    for seed in range(episodes):
        obs, _ = env.reset(seed=seed)
        agent.reset()
        for t in range(1, env.unwrapped.max_steps + 1):
            obs, reward, terminated, truncated, _ = env.step(agent.act(obs))
            if terminated or truncated:
                wins += reward > 0
                steps += [t] if reward > 0 else []
                break
    return {"success": wins / episodes, "mean_steps": statistics.mean(steps) if steps else None}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--out", default="docs/upstream", help="writes OUT.csv and OUT.md")
    parser.add_argument("--levels", default=None, help="comma-separated upstream ids (default: every GoTo)")
    parser.add_argument("--sets", default=",".join(SETS), help="comma-separated shipped sets")
    parser.add_argument("--views", default=",".join(VIEWS), help="full (FullyObsWrapper), raw (the 7x7 view)")
    args = parser.parse_args()
    levels = args.levels.split(",") if args.levels else upstream_levels()
    agents = {}
    for shipped in args.sets.split(","):
        try:
            agents[shipped, "ucap"] = ucap.load_agent(shipped, embodiment="standard", threads=1)
            agents[shipped, "il"] = ucap.load_agent(policy=shipped, embodiment="standard", threads=1)
        except UcapError as error:
            print(f"skipping {shipped}: {error}", flush=True)
    rows = []
    views = args.views.split(",")
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                            cwd=Path(__file__).parent).stdout.strip() or "unknown"
    for level, view in ((level, view) for level in levels for view in views):
        full, _ = make(level, "full").reset(seed=0)
        obs, _ = make(level, view).reset(seed=0)
        grid = "x".join(map(str, full["image"].shape[:2]))
        for (shipped, method), agent in agents.items():
            row = {"level": level, "grid": grid, "objects": objects(full["image"]), "set": shipped, "method": method,
                   "view": view, "episodes": args.episodes, "commit": commit}
            try:
                agent.reset()
                agent.act(obs)  # the check act makes: a grid, a view or an instruction the set cannot take
            except UcapError as error:
                rows.append({**row, "taken": False, "reason": str(error)})
                continue
            try:
                result = play(level, agent, args.episodes, view)
            except UcapError as error:  # a raw view that fits the model's room at first, and later does not
                rows.append({**row, "taken": False, "reason": f"{error} (in an episode)"})
                continue
            rows.append({**row, **result, "taken": True, "reason": ""})
            print(f"{level:<30} {shipped:<34} {method:<5} {view:<5} success {result['success']:.2f}", flush=True)
    out = Path(args.out)
    kept = [row for row in _read(out.with_suffix(".csv")) if (row["set"], row.get("view") or "full") not in
            {(s, v) for s, _ in agents for v in views}]
    write(kept + rows, out, args.episodes)


def _read(path: Path) -> list[dict]:
    """The rows of an earlier run (the sets this run does not measure are kept, so each set can be run apart)."""
    if not path.exists():
        return []
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    for row in rows:
        row["taken"] = row["taken"] == "True"
        row["view"] = row.get("view") or "full"  # rows from before raw views
        for key in ("success", "mean_steps"):
            row[key] = float(row[key]) if row.get(key) else None
    return rows


def write(rows: list[dict], out: Path, episodes: int) -> None:
    rows = sorted(rows, key=lambda r: (r["level"], r["set"], r["view"], r["method"]))
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out.with_suffix(".csv"), "w", newline="") as f:
        writer = csv.DictWriter(f, FIELDS)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: (f"{v:.3f}" if isinstance(v, float) else v) for k, v in row.items()})
    taken = [r for r in rows if r["taken"]]
    lines = [f"# The shipped agents on minigrid's own GoTo levels ({episodes} seeds each)", "",
             "Made by `python benchmarks/upstream_levels.py` (the standard agent, minigrid's own 7 actions, "
             "a plain gymnasium loop up to the level's own `max_steps`). View: `full` is `FullyObsWrapper`'s "
             "grid; `raw` is minigrid's own 7x7 observation, no wrapper: UCAP keeps a map of what the agent has "
             "seen and turns in place until the mission's object is in it (a scripted search: "
             "`ucap.act.viewmap`), in the one-room 8x8 levels. Objects: balls, boxes and keys on the grid of "
             "seed 0; the shipped sets were trained with 4 (8x8) and 7 (maze). Steps: mean steps of the won "
             "episodes; speed is `benchmarks/act_latency.py`'s, measured on an idle machine. Each set's rows "
             "ran at the commit named (its inference defaults then: see docs/CHANGELOG.md): "
             + "; ".join(f"{shipped} `{c}`" for shipped, c in dict.fromkeys((r["set"], r.get("commit") or "?")
                                                                           for r in taken)) + ".", "",
             "| level | grid | objects | set | view | UCAP | IL | UCAP steps | IL steps |",
             "|---|---|---|---|---|---|---|---|---|"]
    for level in dict.fromkeys(r["level"] for r in taken):
        for shipped, view in dict.fromkeys((r["set"], r["view"]) for r in taken if r["level"] == level):
            pair = {r["method"]: r for r in taken if r["level"] == level and r["set"] == shipped
                    and r["view"] == view}
            u, i = pair.get("ucap"), pair.get("il")
            lines.append(f"| {level} | {(u or i)['grid']} | {(u or i)['objects']} | {shipped} | {view} | "
                         + " | ".join(f"{r['success']:.2f}" if r else "-" for r in (u, i)) + " | "
                         + " | ".join(f"{r['mean_steps']:.1f}" if r and r["mean_steps"] else "-" for r in (u, i))
                         + " |")
    lines += ["", "What no shipped agent takes, per level and view (the reason is `act`'s own error line):", "",
              "| level | grid | view | reason, per set and method |", "|---|---|---|---|"]
    for level, view in dict.fromkeys((r["level"], r["view"]) for r in rows):
        refused = [r for r in rows if r["level"] == level and r["view"] == view]
        if any(r["taken"] for r in refused):
            continue
        reasons = "; ".join(dict.fromkeys(f"{r['set']} {r['method']}: {r['reason']}" for r in refused))
        lines.append(f"| {level} | {refused[0]['grid']} | {view} | {reasons} |")
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
