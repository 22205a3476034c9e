"""The ``ucap`` command line.

Every sub-command is a thin layer over the library: it parses arguments,
calls one function, and prints a table (or JSON with ``--json``). Mistakes a
user can make end in one ``ucap: error: ...`` line: exit status 2 for a bad
command line (the line points at ``--help``), 1 for an error while running.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import sys
import threading

from tqdm import tqdm

from ucap.core.embodiments import PRIMITIVES, all_embodiments, load_embodiments, parse_agents
from ucap.core.errors import UcapError
from ucap.core.observations import OBSERVATIONS
from ucap.core.options import add_options, explicit, number

EMBODIMENTS_HELP = ("a TOML or JSON file of new agents, one NAME = [PRIMITIVE, ...] each (or NAME = {actions = [...], "
                    "observation = \"egocentric\"}), that every agent option then accepts by name (default: "
                    "$UCAP_EMBODIMENTS)")


class _Parser(argparse.ArgumentParser):
    """argparse, but bad arguments give one error line instead of usage + error; --help shows defaults.
    Every command, before or after its name, takes --embodiments."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.add_argument("--embodiments", metavar="FILE", default=argparse.SUPPRESS, help=EMBODIMENTS_HELP)

    def error(self, message):
        self.exit(2, f"ucap: error: {message} (see '{self.prog} --help')\n")


_non_negative = number(int, 0)
_positive = number(int, 1)
#: Bounds of the counts of a command line (episodes per agent at the longest level's budget take minutes
#: each on a CPU; each worker is a process with its own copy of the models and data).
_episodes = number(int, 1, 100_000)
_workers = number(int, 1, 512)
_fraction = number(float, above=0, below=1)


# --- arguments shared by several commands: each name, help and default is written here once ----------

AGENTS_HELP = ("agent name or id, a comma list, or 'all' for the 8 paper agents; the union embodiment is '8' or "
               "'union'; a new agent is NAME=PRIMITIVE,PRIMITIVE,... and one that sees only its 7x7 view ends in "
               "@egocentric (codes) or @pixels (RGB 56x56), e.g. eye=left,right,forward,done@egocentric (see "
               "`ucap agents`)")
AGENT_HELP = "agent name or id, or a new agent NAME=PRIMITIVE,PRIMITIVE,...[@egocentric|@pixels]"
LEVEL_HELP = "goto, goto-distractor or goto-distractor-large"


def _add_level(p, required: bool = True, help: str = LEVEL_HELP) -> None:
    p.add_argument("--level", required=required, help=help)


def _add_agent(p, default: str | None = None, help: str = AGENTS_HELP, required: bool = False) -> None:
    shown = f" (default: {default})" if default is not None else ""
    p.add_argument("--agent", default=default, required=required, help=help + shown)


def _add_out(p, help: str, required: bool = True) -> None:
    p.add_argument("--out", required=required, help=help)


def _add_force(p, what: str) -> None:
    p.add_argument("--force", action="store_true", help=f"replace an existing {what} at --out (never another file)")


def _add_seed(p, help: str) -> None:
    p.add_argument("--seed", type=_non_negative, default=0, help=f"{help} (default: 0)")


def _add_episodes(p, default: int, help: str) -> None:
    p.add_argument("--episodes", type=_episodes, default=default, help=f"{help} (default: {default}, at most 100000)")


def _add_json(p, help: str = "print the result as JSON") -> None:
    p.add_argument("--json", action="store_true", help=help)


def _add_quiet(p) -> None:
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _add_scale(p, help: str, default: str | None = None, data: bool = False) -> None:
    """``--preset``: a run scale (demo, quick, paper; ucap.experiments.presets), or with ``data`` a dataset
    preset (ucap.data.presets: the same names and smoke, without importing torch)."""
    if data:
        from ucap.data.presets import PRESETS
    else:
        from ucap.experiments.presets import PRESETS

    shown = f" (default: {default})" if default else ""
    p.add_argument("--preset", choices=tuple(PRESETS), default=default, help=help + shown)


def cmd_agents(args) -> None:
    table = [e.to_dict() for e in all_embodiments()]
    if args.json:
        print(json.dumps(table, indent=2))
        return
    print(f"{'id':>2}  {'name':<13} {'sees':<10} legal actions")
    for row in table:
        names = ", ".join(f"{a}:{n}" for a, n in zip(row["actions"], row["action_names"]))
        print(f"{row['id']:>2}  {row['name']:<13} {row.get('observation', 'full'):<10} {names}")
    print("\nobservations (NAME=PRIMITIVE,...@OBSERVATION; full unless given):")
    for name, what in OBSERVATIONS.items():
        print(f"    {name:<10} {what}")
    print("\nprimitive actions:")
    for p in PRIMITIVES:
        print(f"{p.id:>2}  {p.name:<25} {p.description}")


def cmd_levels(args) -> None:
    from ucap.world.envs import LEVELS, make_env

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
    from ucap.world.envs import parse_levels
    from ucap.world.expert import run_expert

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


def _command_line() -> str:
    return "ucap " + " ".join(sys.argv[1:])


class _Progress:
    """A tqdm bar that can be re-targeted for each dataset of a preset."""

    def __init__(self, quiet: bool, desc: str):
        self.quiet, self.label, self.total, self.bar = quiet, desc, 0, None

    def start(self, label: str, total: int) -> None:
        self.label, self.total = label, total
        if self.bar is not None:
            self.bar.reset(total=total)
            self.bar.set_description(label)

    def __call__(self, n: int) -> None:
        if self.bar is None:  # created on the first progress, so input errors print no bar first
            self.bar = tqdm(total=self.total, desc=self.label, unit="ep", disable=self.quiet, file=sys.stderr,
                            dynamic_ncols=True, mininterval=0.5)
        self.bar.update(n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def cmd_data_generate(args) -> None:
    from ucap.data.generate import GenerationConfig, generate
    from ucap.data.presets import build_preset

    given = explicit(args, GenerationConfig)
    if args.preset:
        if args.shard or given.keys() - {"level", "seed", "min_length"}:
            raise UcapError("--preset builds every agent's datasets: drop --agent/--episodes/--split/--block-size/"
                            "--shard")
        progress = _Progress(args.quiet, "generate")
        try:
            paths = build_preset(args.preset, args.level, args.out, workers=args.workers, command=_command_line(),
                                 on_start=progress.start, progress=progress,
                                 **{k: v for k, v in given.items() if k != "level"})
        finally:
            progress.close()
        for stem, path in paths.items():
            print(f"{stem:<22} {path}")
        return
    if "agent" not in given or "episodes" not in given:
        raise UcapError("give --agent and --episodes (or --preset)")
    config = GenerationConfig(**given)
    total = config.total_generated
    progress = _Progress(args.quiet, f"{config.level}/{config.agent}/{config.split}")
    progress.start(f"{config.level}/{config.agent}/{config.split}", total)
    try:
        path = generate(config, args.out, workers=args.workers, shard=args.shard, command=_command_line(),
                        progress=progress)
    finally:
        progress.close()
    print(path)


def cmd_data_merge(args) -> None:
    from ucap.data.generate import merge

    print(merge(args.shards, args.out, command=_command_line()))


def cmd_data_mix(args) -> None:
    from ucap.data.store import write_mix

    print(write_mix(args.datasets, args.out, command=_command_line()))


def cmd_data_examples(args) -> None:
    from ucap.data.examples import generate_examples

    path = generate_examples(args.level, parse_agents(args.agent), args.out, per_agent=args.per_agent,
                             seed=args.seed, command=_command_line())
    print(path)


def cmd_data_info(args) -> None:
    from ucap.data.store import open_dataset

    info = open_dataset(args.path).summary(verify=not args.no_verify)
    if args.json:
        print(json.dumps(info, indent=2))
    else:
        for key, value in info.items():
            if value is not None:
                print(f"{key:<20} {value}")
    if isinstance(info["checksums"], list):
        raise UcapError(f"{args.path} is corrupted: {'; '.join(info['checksums'])}")


def cmd_data_export(args) -> None:
    from ucap.data.minari import export_minari

    print(export_minari(args.path, args.out, dataset_id=args.id))


def cmd_data_import(args) -> None:
    from ucap.data.minari import import_minari

    print(import_minari(args.source, args.out))


def _add_data_commands(sub) -> None:
    from ucap.data.generate import GenerationConfig

    data = sub.add_parser("data", help=COMMANDS["data"],
                          description="Expert demonstration datasets (zarr).")
    dsub = data.add_subparsers(dest="data_command", required=True, parser_class=_Parser)

    p = dsub.add_parser("generate", help="generate an expert dataset (parallel, resumable, deterministic)",
                        description=(
                            "Generate expert episodes for one agent, or with --preset every dataset of a "
                            "preset for one level. The same arguments always give the same episodes, "
                            "whatever --workers. If killed, run the same command again to finish the job."))
    add_options(p, GenerationConfig, required={"level"},
                defaults={"agent": "none, give it without --preset", "episodes": "none, give it without --preset"})
    _add_out(p, "dataset path (NAME.zarr), or a directory with --preset")
    p.add_argument("--workers", type=_workers, default=None, help="processes (default: all cores, at most 512)")
    p.add_argument("--shard", help="i/n: make only shard i of n (join them with `ucap data merge`)")
    _add_scale(p, "build every agent's train/val/large datasets, the pooled mixes and examples", data=True)
    _add_quiet(p)
    p.set_defaults(func=cmd_data_generate)

    p = dsub.add_parser("merge", help="join the shards of one generation",
                        description="Join shards made with --shard i/n into the dataset one machine would make.")
    p.add_argument("shards", nargs="+", help="shard directories")
    _add_out(p, "dataset path")
    p.set_defaults(func=cmd_data_merge)

    p = dsub.add_parser("mix", help="pool datasets of one level (no frames copied)",
                        description="A pooled dataset over several datasets of the same level; frames are "
                                    "referenced, not copied, and the agent of each episode is kept.")
    p.add_argument("datasets", nargs="+", help="dataset paths")
    _add_out(p, "path of the mix")
    p.set_defaults(func=cmd_data_mix)

    p = dsub.add_parser("examples", help="example trajectories for example conditioning",
                        description="For each agent, trajectories from real train layouts that execute each of "
                                    "its legal moves and turns once.")
    _add_level(p)
    _add_out(p, "path of the examples dataset")
    _add_agent(p, "all")
    p.add_argument("--per-agent", type=number(int, 1, 1000), default=1, help="examples per agent (default: 1)")
    _add_seed(p, "root seed of the layout stream")
    p.set_defaults(func=cmd_data_examples)

    p = dsub.add_parser("info", help="describe and verify a dataset",
                        description="Episodes, frames, agents, lengths, unique start states, split, seed range "
                                    "and checksum status of a dataset or mix.")
    p.add_argument("path")
    _add_json(p)
    p.add_argument("--no-verify", action="store_true", help="skip recomputing checksums")
    p.set_defaults(func=cmd_data_info)

    from ucap.data.minari import FORMATS

    p = dsub.add_parser("export", help="write a dataset in a standard format (Minari)",
                        description="Write a dataset or mix as a Minari dataset (HDF5) under the Minari root --out, "
                                    "loadable with MINARI_DATASETS_PATH=OUT and minari.load_dataset(ID); the ucap "
                                    "metadata travels along, so `ucap data import` restores the dataset.")
    p.add_argument("--format", required=True, choices=FORMATS, help="the format to write")
    p.add_argument("path", help="the dataset or mix")
    _add_out(p, "Minari datasets root directory (what MINARI_DATASETS_PATH names)")
    p.add_argument("--id", help="Minari dataset id (default: ucap/<level>/<dataset name>-v0)")
    p.set_defaults(func=cmd_data_export)

    p = dsub.add_parser("import", help="read a dataset back from a standard format (Minari)",
                        description="Read a Minari dataset made by `ucap data export` into a ucap dataset (a mix "
                                    "comes back as a plain dataset holding its episodes).")
    p.add_argument("--format", required=True, choices=FORMATS, help="the format to read")
    p.add_argument("source", help="the Minari dataset's directory, or its id under MINARI_DATASETS_PATH")
    _add_out(p, "dataset path (NAME.zarr)")
    p.set_defaults(func=cmd_data_import)


def _add_run_flags(p) -> None:
    """Flags of a training command that are not part of the run's config."""
    p.add_argument("--resume", action="store_true", help="continue the run in --out (a new or empty --out starts "
                   "one); without it an --out holding a run is refused")
    _add_quiet(p)


#: Options of a run that the user must give.
_RUN_REQUIRED = {"data", "out"}


def cmd_train_planner(args) -> None:
    from ucap.train.planner import TrainConfig, apply_preset, train_planner

    given = explicit(args, TrainConfig)
    print(train_planner(apply_preset(TrainConfig(**given), set(given)), resume=args.resume,
                        progress=not args.quiet))


def cmd_train_ivd(args) -> None:
    from ucap.models.ivd import IVD
    from ucap.train.ivd import IVDTrainConfig, train_ivds

    runs = train_ivds(IVDTrainConfig(**explicit(args, IVDTrainConfig)), resume=args.resume, progress=not args.quiet)
    for name, path in runs.items():
        acc = IVD.load(path).metrics.get("val_accuracy")
        print(f"{name:<13} {path}  validation accuracy {acc:.4f}" if acc is not None else f"{name:<13} {path}")


def cmd_train_dynamics(args) -> None:
    from ucap.models.dynamics import DynamicsTrainConfig, train_dynamics

    path, accuracy = train_dynamics(DynamicsTrainConfig(**explicit(args, DynamicsTrainConfig)),
                                    progress=not args.quiet)
    print(path)
    for name, value in accuracy.items():
        print(f"  {name:<13} next-pose accuracy {value:.4f}")


def cmd_train_il(args) -> None:
    from ucap.train.il import ILTrainConfig, train_il

    print(train_il(ILTrainConfig(**explicit(args, ILTrainConfig)), resume=args.resume, progress=not args.quiet))


def _inference(args):
    """The inference config: ``--inference``'s preset (on ``--level``: efficient is the level's measured best),
    then every inference option the user set."""
    from ucap.act.methods import InferenceConfig, get_inference

    return get_inference(args.inference, getattr(args, "level", None)).with_overrides(**explicit(args, InferenceConfig))


#: How each file an --out names begins (what ``--force`` may replace), by suffix.
_SIGNATURES = {".png": b"\x89PNG\r\n\x1a\n", ".gif": b"GIF8"}


def _check_out(path: str, force: bool, suffix: str | None = None) -> None:
    """Refuse an --out that cannot be written, that is an existing file without ``--force`` or not an output
    of this command, or (with ``suffix``) is not of the format written, before any work."""
    from pathlib import Path

    from ucap.core.locks import check_file_output, starts_with
    from ucap.eval.evaluate import is_report

    if suffix is not None and Path(path).suffix.lower() != suffix:
        raise UcapError(f"--out {path}: this command writes a {suffix[1:].upper()} image; name the file *{suffix}")
    if suffix is None:
        check_file_output(path, force, is_report, "ucap evaluation report")
    else:
        check_file_output(path, force, starts_with(_SIGNATURES[suffix]), f"{suffix[1:].upper()} image")


def cmd_sample(args) -> None:
    from ucap.act.methods import load_planner
    from ucap.core.embodiments import get_embodiment
    from ucap.eval.render import sample_figure, save_png

    _check_out(args.out, args.force, ".png")
    inference = _inference(args)
    planner = load_planner(args.planner, inference)
    agent = get_embodiment(args.agent)
    image, mission = sample_figure(planner, args.level or planner.level, agent, args.seed, inference)
    print(save_png(image, args.out))
    print(f"{mission!r}, agent {agent.name}: top row = start + planned frames, "
          "bottom row = start + the expert's true next frames")


def _method(args):
    """The method (:class:`ucap.act.methods.Method`) of --planner/--ivd/--oracle-planner/--expert/--policy. What
    building it says (``learning the dynamics model from ...``) is printed once it is built: a model refused
    after that line (a damaged planner) is then the one error line alone."""
    import io

    from ucap.act.methods import MethodChoice, build_method

    said = io.StringIO()
    with contextlib.redirect_stderr(said):
        method = build_method(args.level, **explicit(args, MethodChoice), inference=_inference(args), seed=args.seed)
    sys.stderr.write(said.getvalue())
    return method


def cmd_finetune(args) -> None:
    from ucap.experiments.presets import get_preset
    from ucap.train.finetune import FinetuneOptions, finetune

    given = explicit(args, FinetuneOptions)
    if given.get("replay") == "none":
        given["replay"] = None
    budget = get_preset(args.preset)  # fixed steps (the paper's), else samples: the same windows for IL and planner
    given.setdefault("steps", budget.finetune_steps)
    samples = None if given["steps"] else budget.finetune_samples
    print(finetune(args.kind, args.source, args.data, args.agent, args.out, samples=samples, progress=not args.quiet,
                   **given))


def cmd_evaluate(args) -> None:
    from ucap.eval.evaluate import evaluate, write_report
    from ucap.world.envs import get_level

    if args.out:
        _check_out(args.out, args.force)
    method = _method(args)
    agents = parse_agents(args.agent)  # after the models, which register the agents they were trained on
    method.note_unknown_actions(agents)
    budget = args.budget or get_level(args.level).eval_steps
    with tqdm(total=len(agents) * budget, desc=f"evaluate {method.name}", unit="step", disable=args.quiet,
              file=sys.stderr, dynamic_ncols=True) as bar:
        report = evaluate(args.level, agents, method.make, method.name, episodes=args.episodes, budget=budget,
                          seed=args.seed, config=method.config, progress=bar.update, split=args.split)
    if args.out:
        write_report(report, args.out)
    if args.json:
        print(json.dumps(report, indent=2))
        return
    print(f"\n{method.name} on {report['level']}: {args.episodes} {args.split} episodes per agent, budget {budget} steps")
    print(f"  {'agent':<13} {'success':>7} {'s.e.':>6} {'reward':>6} {'steps':>6}  plan valid/static/feasible/executed")
    for name, r in report["results"].items():
        diag = r.get("plan_diagnostics")
        extra = ""
        if diag:
            feasible = "-" if diag["feasible_rate"] is None else f"{diag['feasible_rate']:.2f}"
            extra = (f"  {diag['valid_rate']:.2f}/{diag['static_rate']:.2f}/{feasible}/"
                     f"{diag['executed_match_rate']:.2f}")
        steps = f"{r['mean_steps_to_success']:.1f}" if r["mean_steps_to_success"] is not None else "-"
        print(f"  {name:<13} {r['success_rate']:>7.3f} {r['stderr']:>6.3f} {r['mean_reward']:>6.3f} {steps:>6}{extra}")
    print(f"  mean over agents: {report['aggregate']['mean_success_rate']:.3f}")


def cmd_render(args) -> None:
    from ucap.core.embodiments import get_embodiment
    from ucap.eval.render import render_episode, save_gif

    _check_out(args.out, args.force, ".gif")
    method = _method(args)
    agent = get_embodiment(args.agent)
    method.note_unknown_actions([agent])
    images, success = render_episode(args.level, agent, args.seed, method.make(), args.budget)
    print(save_gif(images, args.out))
    print(f"{method.name}, agent {agent.name}, seed {args.seed}: {'success' if success else 'failure'} after "
          f"{len(images) - 1} steps (left: the real grid; right: the plan being executed)")


def _add_inference_options(p, exclude: tuple[str, ...] = ()) -> None:
    from ucap.act.methods import INFERENCE_PRESETS, InferenceConfig
    from ucap.core.level_settings import LEVEL_SETTINGS

    p.add_argument("--inference", choices=tuple(INFERENCE_PRESETS), default="efficient",
                   help="inference preset, before the options below: efficient = the measured best, reference = "
                        "the paper's protocol (64 Heun steps, no snapping, the whole plan run) (default: efficient)")
    add_options(p, InferenceConfig, exclude=exclude)
    per_level = ", ".join(f"{v['nfe']} on {level}" for level, s in LEVEL_SETTINGS.items()
                          if "nfe" in (v := s.get("inference", {})))
    nfe = next(a for a in p._actions if a.dest == "nfe")
    nfe.help += f" on the 8x8 levels; --inference efficient plans with {per_level} (the maze), its measured best"


def _add_method_options(p) -> None:
    from ucap.act.methods import MethodChoice

    add_options(p, MethodChoice, defaults={"dynamics_model": "the pretrained set's when --ivd is pretrained:NAME"})
    _add_inference_options(p)
    p.add_argument("--budget", type=number(int, 1, 1000), help="step budget (default: the level's, 18 on 8x8 "
                                                               "levels, 102 in the maze)")


def _add_finetune_command(sub) -> None:
    from ucap.train.finetune import FinetuneOptions

    p = sub.add_parser("finetune", help=COMMANDS["finetune"],
                       description=(
                           "Finetune a pooled IL policy or planner on one (unseen) agent's own dataset, with the "
                           "same budget for both (--preset). A heads policy gains a head for the agent; a planner "
                           "also needs that agent's IVD (`ucap train ivd`)."))
    p.add_argument("kind", choices=["il", "planner"])
    p.add_argument("--from", dest="source", required=True, help="the pooled run directory (or checkpoint)")
    p.add_argument("--data", required=True, help="the agent's training dataset")
    _add_agent(p, help="the agent to finetune for", required=True)
    _add_out(p, "run directory")
    add_options(p, FinetuneOptions, defaults=FinetuneOptions.DEFAULTS)
    _add_scale(p, "finetuning budget: the run scale's finetuning samples (the same for IL and the planner); demo, "
                  "as in every command, is a smoke test: give --preset quick to finetune a quick-scale model",
               default="demo")
    _add_quiet(p)
    p.set_defaults(func=cmd_finetune)


def _add_render_command(sub) -> None:
    p = sub.add_parser("render", help=COMMANDS["render"],
                       description="Run one episode with a method and save a GIF: at each step the real grid and "
                                   "the plan being executed, drawn with minigrid's renderer.")
    _add_level(p)
    _add_agent(p, "standard", help=AGENT_HELP)
    _add_seed(p, "layout seed")
    _add_out(p, "GIF file (new, or a GIF with --force)")
    _add_force(p, "GIF")
    _add_method_options(p)
    p.set_defaults(func=cmd_render)


def _add_evaluate_command(sub) -> None:
    p = sub.add_parser("evaluate", help=COMMANDS["evaluate"],
                       description=(
                           "Evaluate the expert, the oracle planner + IVDs, UCAP (planner + IVDs) or an IL policy "
                           "on the same test layouts (never in any training set) with the same step budget, and "
                           "report per agent the success rate with its standard error, mean reward, steps to "
                           "success and plan diagnostics."))
    _add_level(p)
    _add_agent(p, "all")
    _add_episodes(p, 512, "test episodes per agent")
    _add_method_options(p)
    _add_seed(p, "root of the evaluation seed stream")
    from ucap.eval.evaluate import EVAL_SPLITS
    p.add_argument("--split", choices=EVAL_SPLITS, default="test",
                   help="layouts to evaluate on: val for choosing options, budgets and NFE, test for the numbers "
                        "you report (default: test)")
    _add_json(p, "print the report as JSON")
    _add_out(p, "also write the JSON report to this file (new, or a report with --force)", required=False)
    _add_force(p, "report")
    _add_quiet(p)
    p.set_defaults(func=cmd_evaluate)


def _add_train_commands(sub) -> None:
    from ucap.train.il import ILTrainConfig
    from ucap.train.ivd import IVDTrainConfig
    from ucap.train.planner import TrainConfig

    train = sub.add_parser("train", help=COMMANDS["train"], description="Train ucap models.")
    tsub = train.add_subparsers(dest="train_command", required=True, parser_class=_Parser)
    p = tsub.add_parser("planner", help="train the EDM diffusion planner",
                        description=(
                            "Train the diffusion planner on windows of 4 frames of an expert dataset (plain or "
                            "pooled). --steps is the total length of the run: the same command with --resume "
                            "continues it, and ends with the same weights as an uninterrupted run. Under "
                            "torchrun it trains with DistributedDataParallel. Options you do not set take "
                            "--preset's values, then the defaults shown."))
    add_options(p, TrainConfig, required=_RUN_REQUIRED)
    _add_run_flags(p)
    p.set_defaults(func=cmd_train_planner)

    p = tsub.add_parser("ivd", help="train inverse dynamics models (one per agent)",
                        description=(
                            "Train an agent's inverse dynamics model on every transition of its episodes. With "
                            "--agent all, one IVD for every agent present in the (pooled) dataset, in OUT/<agent>/."))
    add_options(p, IVDTrainConfig, required=_RUN_REQUIRED)
    _add_run_flags(p)
    p.set_defaults(func=cmd_train_ivd)

    from ucap.models.dynamics import DynamicsTrainConfig

    p = tsub.add_parser("dynamics", help="learn a dynamics model (what each primitive does) from transitions",
                        description=(
                            "Learn the dynamics model that --dynamics learned (the default) snaps plans with: for "
                            "each primitive and heading the pose change it makes, and which kinds of cell the "
                            "agent enters or is stopped by, counted over every transition of --data (the "
                            "training agents' datasets; seconds on a CPU). An agent whose primitives all occur "
                            "in --data needs no data of its own; add a few episodes of an agent with a new "
                            "primitive to --data."))
    add_options(p, DynamicsTrainConfig, required=_RUN_REQUIRED)
    _add_quiet(p)
    p.set_defaults(func=cmd_train_dynamics)

    p = tsub.add_parser("il", help="train an imitation-learning baseline (sa, union or heads)",
                        description=(
                            "Train a BabyAI-style policy (conv + FiLM on the instruction + MLP) on every transition "
                            "of a dataset."))
    add_options(p, ILTrainConfig, required=_RUN_REQUIRED)
    _add_run_flags(p)
    p.set_defaults(func=cmd_train_il)


def _add_sample_command(sub) -> None:
    p = sub.add_parser("sample", help=COMMANDS["sample"],
                       description="Plan from a real start state and save a PNG: the start and the planned frames "
                                   "(top), the start and the expert's true next frames (bottom).")
    p.add_argument("--planner", required=True, help="planner run directory or checkpoint")
    _add_level(p, required=False, help="level (default: the planner's)")
    _add_agent(p, "standard", help=AGENT_HELP)
    _add_seed(p, "layout seed")
    _add_out(p, "PNG file (new, or a PNG with --force)")
    _add_force(p, "PNG")
    _add_inference_options(p, exclude=("snap", "execute"))
    p.set_defaults(func=cmd_sample)


def cmd_reproduce(args) -> None:
    from ucap.experiments.reproduce import ReproduceOptions, reproduce

    paths = reproduce(args.what, args.level, args.preset, args.out, **explicit(args, ReproduceOptions))
    for path in paths:
        print(path)
    for path in paths:  # the tables of table1, fewshot and zeroshot
        if path.suffix == ".md":
            print()
            print(path.read_text())


def _add_reproduce_command(sub) -> None:
    from ucap.experiments.reproduce import PIPELINES, ReproduceOptions

    p = sub.add_parser("reproduce", help=COMMANDS["reproduce"],
                       description=(
                           "Build (or reuse) every dataset, IVD, planner and baseline a result needs, evaluate "
                           "them on the shared test episodes and write the result into --out. Every stage is "
                           "cached in OUT/stages by the content of its config and inputs: running again after "
                           "an interruption, or with one setting changed, rebuilds only what changed. Presets: "
                           "demo (about 5 minutes on 2 CPU cores, a smoke test), quick (meaningful numbers on "
                           "2 CPU cores, about 2 hours for 2 seeds), paper (the reference's sizes and 4 seeds, "
                           "for GPUs). Independent stages run in parallel (--workers, or a Ray cluster). "
                           "Beyond the paper, `ucap reproduce fewshot --level goto-distractor --preset quick` "
                           "measures how many episodes a new agent needs (fewshot.md, .csv, .png), and "
                           "`ucap reproduce zeroshot` how well agents no planner trained on do (zeroshot.md, .csv)."))
    p.add_argument("what", nargs="+", choices=PIPELINES, metavar="PIPELINE",
                   help="one or several (one executor runs all their stages, each shared stage once) of "
                        f"{', '.join(PIPELINES)}. table1: every method on the training agents (0-5) and the held-out ones (6-7); figure1: "
                        "agent conditioning, single-agent against pooled planners, for the standard agent and the mean over "
                        "the training agents (the quick maze: the standard agent alone, as the paper; quick 8x8: at 5,000 episodes "
                        "per agent and at the N where the transfer study in the same --out finds single-agent planners "
                        "furthest below the pooled one on validation layouts); nfe: success against "
                        "network evaluations; fewshot (beyond the paper): the held-out agents' test success "
                        "against N, the new agent's episodes (the preset's grid: demo 10, 100, 1000; quick 10 to "
                        "1000), for UCAP with only a new IVD trained on them, UCAP with the planner finetuned on "
                        "them too, and IL-CA-Union / IL-CA-AH finetuned on them, plus the new IVD's accuracy; "
                        "every 20th of the N episodes is held out for validation and no other episode of the "
                        "agent is used; it reuses table1's pooled models in the same --out; zeroshot (beyond "
                        "the paper): planner designs on agents no planner trained on (the held-out ones and three "
                        "new ones), with their own IVDs and with the universal IVD; transfer (beyond the paper): "
                        "does pooling help when each agent has little data? Every method trained on each training "
                        "agent's first N episodes alone (the preset's grid: quick 30 to 5,000), IL-SA and "
                        "single-agent planners on their own N, IL-CA and UCAP on the pooled 6N; agents: every "
                        "method on every agent, one column each (UCAP fully learned and with the true dynamics, the "
                        "learned ceiling, IL-SA-Small, IL-CA-Union, IL-CA-AH: Table 1's stages, where Table 1 is "
                        "more than a scale affords: the maze)")
    p.add_argument("--level", default="goto-distractor",
                   help="goto-distractor (the default), goto-distractor-large (the maze) or goto")
    _add_scale(p, "run scale (demo, as in every command, is a smoke test; quick gives meaningful numbers)",
               default="demo")
    _add_out(p, "results directory (also holds the stage cache): new or empty, or an earlier reproduce --out, "
               "whose finished stages are reused")
    add_options(p, ReproduceOptions, defaults=ReproduceOptions.DEFAULTS)
    p.set_defaults(func=cmd_reproduce)


def cmd_cache_export(args) -> None:
    from ucap.experiments.stages import export_records

    print(f"{export_records(args.run, args.dest)} stage records written to {args.dest}")


def cmd_cache_import(args) -> None:
    from ucap.experiments.stages import import_records

    print(f"{import_records(args.source, args.run)} stage records added to {args.run}")


def _add_cache_commands(sub) -> None:
    cache = sub.add_parser("cache", help=COMMANDS["cache"], description=(
        "Carry a `ucap reproduce` run to another machine without its models and datasets. A record is a finished "
        "stage's stage.json (its result and budget: kilobytes), marked record-only. A run that holds records "
        "writes every table and plot that reads their results, and rebuilds a record only when a stage that still "
        "has to run reads its files (a model that a missing evaluation needs, say). A long run can go on where "
        "it stopped: export it, carry the records, import them into the new machine's --out, and reproduce "
        "again."))
    csub = cache.add_subparsers(dest="cache_command", required=True, parser_class=_Parser)
    p = csub.add_parser("export", help="write the records of a run's finished stages into DEST",
                        description="Copy the stage.json of every finished stage of RUN (a reproduce --out) into "
                                    "DEST/stages/, each marked record-only.")
    p.add_argument("run", metavar="RUN", help="a `ucap reproduce --out` directory")
    p.add_argument("dest", metavar="DEST", help="where the records go (created; records already there are replaced)")
    p.set_defaults(func=cmd_cache_export)
    p = csub.add_parser("import", help="add the records of SOURCE to a run",
                        description="Copy every record of SOURCE (a `ucap cache export` DEST) whose stage RUN has "
                                    "not finished into RUN/stages/; a half-done stage there gives way to the record.")
    p.add_argument("source", metavar="SOURCE", help="records written by `ucap cache export`")
    p.add_argument("run", metavar="RUN", help="a `ucap reproduce --out` directory (created if missing)")
    p.set_defaults(func=cmd_cache_import)


def _add_listing_commands(sub) -> None:
    p = sub.add_parser("agents", help=COMMANDS["agents"],
                       description="The embodiment registry: id, name and legal primitive actions.")
    _add_json(p, "print the table as JSON")
    p.set_defaults(func=cmd_agents)


def cmd_info(args) -> None:
    from ucap.eval.info import describe, format_info

    info = describe(args.path)
    print(json.dumps(info, indent=2, default=str) if args.json else format_info(info))


def _add_info_command(sub) -> None:
    p = sub.add_parser("info", help=COMMANDS["info"],
                       description="What PATH holds: its kind, level, agents, config, steps and budget. PATH is a "
                                   "dataset (.zarr), a run directory, a checkpoint (.pt), a stage directory of "
                                   "`ucap reproduce`, a directory of IVDs, or pretrained:NAME.")
    p.add_argument("path", metavar="PATH")
    _add_json(p, "print it as JSON")
    p.set_defaults(func=cmd_info)


def _add_levels_command(sub) -> None:
    p = sub.add_parser("levels", help=COMMANDS["levels"],
                       description="The GoTo levels with their gymnasium ids, grid sizes and step budgets.")
    _add_json(p, "print the table as JSON")
    p.set_defaults(func=cmd_levels)


def _add_expert_command(sub) -> None:
    from ucap.core.options import default_of
    from ucap.data.generate import GenerationConfig

    p = sub.add_parser("expert", help=COMMANDS["expert"],
                       description=(
                           "Run the shortest-path expert for each agent on layouts with seeds S, S+1, ... "
                           "Layouts whose plan is shorter than --min-length actions are skipped, so each "
                           "agent gets exactly --episodes episodes. Every agent sees the same layouts."))
    _add_level(p, help=LEVEL_HELP + ", a comma list, or 'all'")
    _add_agent(p, "all")
    _add_episodes(p, 100, "episodes per agent")
    _add_seed(p, "first layout seed")
    min_length = default_of(GenerationConfig, "min_length")
    p.add_argument("--min-length", type=_non_negative, default=min_length,
                   help=f"skip layouts whose plan has fewer actions (default: {min_length}, as the datasets)")
    _add_json(p, "print one JSON object (a list for several levels)")
    _add_quiet(p)
    p.set_defaults(func=cmd_expert)


#: The sub-commands and their one-line help; each builds its full parser only when it runs, so
#: ``ucap agents`` does not import torch.
COMMANDS = {
    "agents": "list the embodiments and their legal actions",
    "levels": "list the levels",
    "info": "what a dataset, run directory, checkpoint, stage or pretrained bundle holds",
    "expert": "run the shortest-path expert and report success and lengths",
    "data": "expert datasets: generate, merge, mix, examples, info, export, import",
    "train": "train models (planner, ivd, il)",
    "sample": "render a real start state and the planner's imagined next frames",
    "evaluate": "evaluate a method on the shared test layouts",
    "render": "draw one episode and its plans as a GIF",
    "finetune": "continue training a pooled model on one agent's data",
    "reproduce": "reproduce the paper: Table 1, Figure 1, success against NFE; the few-shot curve and the transfer study",
    "cache": "carry a reproduce run to another machine as records of its finished stages: export, import",
}
_BUILDERS = {"agents": _add_listing_commands, "levels": _add_levels_command, "info": _add_info_command, "expert": _add_expert_command,
             "data": _add_data_commands, "train": _add_train_commands, "sample": _add_sample_command,
             "evaluate": _add_evaluate_command, "render": _add_render_command, "finetune": _add_finetune_command,
             "reproduce": _add_reproduce_command, "cache": _add_cache_commands}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``ucap`` parser; with ``command``, only that sub-command's options are built (the others are
    listed with their help), so a command imports only what it needs. ``None`` builds every command."""
    parser = _Parser(prog="ucap", description=(
        "Universal cross-agent policies on BabyAI GoTo levels: embodiments, levels, "
        "the shortest-path expert, expert datasets, the diffusion planner, IVDs, IL baselines, one evaluation "
        "harness, and `ucap reproduce` for the paper's Table 1 and Figure 1."))
    from ucap.core import __version__
    parser.add_argument("--version", action="version", version=f"ucap {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name, help_text in COMMANDS.items():
        if command in (None, name):
            _BUILDERS[name](sub)
        else:
            sub.add_parser(name, help=help_text)
    return parser


def _command_of(argv: list[str]) -> str | None:
    """The sub-command: the first word that is neither an option nor the file of a leading --embodiments."""
    return next((a for before, a in zip([None, *argv], argv) if not a.startswith("-") and before != "--embodiments"),
                None)


class Terminated(KeyboardInterrupt):
    """SIGTERM (``kill``, a scheduler ending a job), raised where the process is, so that it unwinds as
    Ctrl-C does: locks released, a run's directory as its last checkpoint left it, one line."""


def _terminate(signum, frame) -> None:
    raise Terminated


@contextlib.contextmanager
def _sigterm_as_interrupt():
    """SIGTERM raises :class:`Terminated` while a command runs (in the main thread: signals go there only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _terminate)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def main(argv: list[str] | None = None) -> int:
    """Run one command. Exit status: 0 done, 1 an error while running, 2 a usage error (both one
    ``ucap: error:`` line; a usage error ends with a pointer to ``--help``), 130 interrupted (Ctrl-C), 143
    terminated (SIGTERM); a closed output pipe (``ucap agents | head``) ends quietly. A file-system error
    that no check caught (a full disk, a permission) is one line too, as a last resort."""
    argv = sys.argv[1:] if argv is None else argv
    with _sigterm_as_interrupt():  # before the parser, which imports torch: seconds a SIGTERM used to kill silently
        return _run(argv)


def _run(argv: list[str]) -> int:
    """:func:`main` in its SIGTERM handler."""
    try:
        args = build_parser(_command_of(argv)).parse_args(argv)
        embodiments = getattr(args, "embodiments", None) or os.environ.get("UCAP_EMBODIMENTS")
        if embodiments:
            load_embodiments(embodiments)
        args.func(args)
        sys.stdout.flush()
    except UcapError as error:
        print(f"ucap: error: {error}", file=sys.stderr)
        return 1
    except Terminated:
        print("ucap: terminated", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        print("ucap: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit
        return 0
    except OSError as error:
        where = f": {error.filename}" if error.filename else ""
        print(f"ucap: error: {error.strerror or error}{where}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
