"""The ``ucap`` command line.

Every sub-command is a thin layer over the library: it parses arguments,
calls one function, and prints a table (or JSON with ``--json``). Mistakes a
user can make end in one ``ucap: error: ...`` line and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import sys

from tqdm import tqdm

from ucap.embodiments import PRIMITIVES, all_embodiments, parse_agents
from ucap.errors import UcapError


class _Parser(argparse.ArgumentParser):
    """argparse, but bad arguments give one error line instead of usage + error."""

    def error(self, message):
        self.exit(2, f"ucap: error: {message} (see '{self.prog} --help')\n")


def _whole_number(minimum: int):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected a number >= {minimum}, got {value}")
        return value
    return parse


_non_negative = _whole_number(0)
_positive = _whole_number(1)


def cmd_agents(args) -> None:
    table = [e.to_dict() for e in all_embodiments()]
    if args.json:
        print(json.dumps(table, indent=2))
        return
    print(f"{'id':>2}  {'name':<13} legal actions")
    for row in table:
        names = ", ".join(f"{a}:{n}" for a, n in zip(row["actions"], row["action_names"]))
        print(f"{row['id']:>2}  {row['name']:<13} {names}")
    print("\nprimitive actions:")
    for p in PRIMITIVES:
        print(f"{p.id:>2}  {p.name:<25} {p.description}")


def cmd_levels(args) -> None:
    from ucap.envs import LEVELS, make_env

    rows = []
    for spec in LEVELS.values():
        env = make_env(spec)
        env.reset(seed=0)  # BabyAI sets max_steps at reset
        rows.append({"name": spec.name, "gym_id": spec.gym_id, "grid": [env.width, env.height],
                     "max_steps": env.max_steps, "eval_steps": spec.eval_steps,
                     "description": spec.description})
    if args.json:
        print(json.dumps(rows, indent=2))
        return
    print(f"{'level':<22} {'gym id':<28} {'grid':<6} {'max':>4} {'eval':>4}  description")
    for r in rows:
        grid = f"{r['grid'][0]}x{r['grid'][1]}"
        print(f"{r['name']:<22} {r['gym_id']:<28} {grid:<6} {r['max_steps']:>4} {r['eval_steps']:>4}  "
              f"{r['description']}")


def cmd_expert(args) -> None:
    from ucap.envs import parse_levels
    from ucap.expert import run_expert

    levels = parse_levels(args.level)
    agents = parse_agents(args.agent)
    outputs = []
    with tqdm(total=len(levels) * len(agents) * args.episodes, desc="expert", unit="ep",
              disable=args.quiet, file=sys.stderr, dynamic_ncols=True) as bar:
        for level in levels:
            results = {}
            for emb in agents:
                bar.set_postfix_str(f"{level.name}/{emb.name}")
                report = run_expert(level, emb, args.episodes, seed=args.seed,
                                    min_length=args.min_length, progress=bar.update)
                results[emb.name] = report.to_dict()
            outputs.append({"level": level.name, "episodes_per_agent": args.episodes,
                            "min_length": args.min_length, "seed": args.seed, "results": results})
    if args.json:
        print(json.dumps(outputs[0] if len(outputs) == 1 else outputs, indent=2))
        return
    for out in outputs:
        print(f"\nexpert on {out['level']}: {args.episodes} episodes per agent of >= {args.min_length} "
              f"actions, layout seeds from {args.seed}")
        print(f"  {'agent':<13} {'success':>7} {'mean len':>8} {'max len':>7} {'skipped':>7}")
        for name, r in out["results"].items():
            print(f"  {name:<13} {r['success_rate']:>7.3f} {r['mean_length']:>8.2f} {r['max_length']:>7} "
                  f"{r['skipped_short']:>7}")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="ucap", description=(
        "Universal cross-agent policies on BabyAI GoTo levels: embodiments, levels, "
        "the shortest-path expert and (soon) datasets, planners and evaluation."))
    from ucap import __version__
    parser.add_argument("--version", action="version", version=f"ucap {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("agents", help="list the embodiments and their legal actions",
                       description="The embodiment registry: id, name and legal primitive actions.")
    p.add_argument("--json", action="store_true", help="print the table as JSON")
    p.set_defaults(func=cmd_agents)

    p = sub.add_parser("levels", help="list the levels",
                       description="The GoTo levels with their gymnasium ids, grid sizes and step budgets.")
    p.add_argument("--json", action="store_true", help="print the table as JSON")
    p.set_defaults(func=cmd_levels)

    p = sub.add_parser("expert", help="run the shortest-path expert and report success and lengths",
                       description=(
                           "Run the shortest-path expert for each agent on layouts with seeds S, S+1, ... "
                           "Layouts whose plan is shorter than --min-length actions are skipped, so each "
                           "agent gets exactly --episodes episodes. Every agent sees the same layouts."))
    p.add_argument("--level", required=True,
                   help="goto, goto-distractor, goto-distractor-large, a comma list, or 'all'")
    p.add_argument("--agent", default="all",
                   help="agent name or id, a comma list, or 'all' for the 8 paper agents (default: all); "
                        "the union embodiment is '8' or 'union'")
    p.add_argument("--episodes", type=_positive, default=100, help="episodes per agent (default: 100)")
    p.add_argument("--seed", type=_non_negative, default=0, help="first layout seed (default: 0)")
    p.add_argument("--min-length", type=_non_negative, default=4,
                   help="skip layouts whose plan has fewer actions (default: 4, as the datasets)")
    p.add_argument("--json", action="store_true", help="print one JSON object (a list for several levels)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_expert)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except UcapError as error:
        print(f"ucap: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("ucap: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
