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

    if args.preset:
        if args.shard or args.episodes or args.split != "train" or args.agent:
            raise UcapError("--preset builds every agent's datasets: drop --agent/--episodes/--split/--shard")
        progress = _Progress(args.quiet, "generate")
        try:
            paths = build_preset(args.preset, args.level, args.out, workers=args.workers, seed=args.seed,
                                 min_length=args.min_length, command=_command_line(),
                                 on_start=progress.start, progress=progress)
        finally:
            progress.close()
        for stem, path in paths.items():
            print(f"{stem:<22} {path}")
        return
    if not args.agent or not args.episodes:
        raise UcapError("give --agent and --episodes (or --preset)")
    config = GenerationConfig(level=args.level, agent=args.agent, episodes=args.episodes, split=args.split,
                              seed=args.seed, min_length=args.min_length, block_size=args.block_size)
    total = sum(config.generated(b) for b in range(config.num_blocks))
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


def _add_data_commands(sub) -> None:
    data = sub.add_parser("data", help="expert datasets: generate, merge, mix, examples, info",
                          description="Expert demonstration datasets (zarr).")
    dsub = data.add_subparsers(dest="data_command", required=True, parser_class=_Parser)

    p = dsub.add_parser("generate", help="generate an expert dataset (parallel, resumable, deterministic)",
                        description=(
                            "Generate expert episodes for one agent, or with --preset every dataset of a "
                            "preset for one level. The same arguments always give the same episodes, "
                            "whatever --workers. If killed, run the same command again to finish the job."))
    p.add_argument("--level", required=True, help="goto, goto-distractor or goto-distractor-large")
    p.add_argument("--agent", help="agent name or id")
    p.add_argument("--episodes", type=_positive, help="number of episodes")
    p.add_argument("--split", default="train", choices=["train", "val", "test"],
                   help="the split whose layouts to use (splits are disjoint by layout content)")
    p.add_argument("--out", required=True, help="dataset path (NAME.zarr), or a directory with --preset")
    p.add_argument("--workers", type=_positive, default=None, help="processes (default: all cores)")
    p.add_argument("--min-length", type=_non_negative, default=4,
                   help="skip layouts whose expert plan has fewer actions (default: 4)")
    p.add_argument("--seed", type=_non_negative, default=0, help="root seed of the layout stream (default: 0)")
    p.add_argument("--shard", help="i/n: make only shard i of n (join them with `ucap data merge`)")
    p.add_argument("--block-size", type=_non_negative, default=0,
                   help="episodes per block (part of the dataset's definition; default: per level)")
    p.add_argument("--preset", choices=["demo", "quick", "paper"],
                   help="build every agent's train/val/large datasets, the pooled mixes and examples")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_data_generate)

    p = dsub.add_parser("merge", help="join the shards of one generation",
                        description="Join shards made with --shard i/n into the dataset one machine would make.")
    p.add_argument("shards", nargs="+", help="shard directories")
    p.add_argument("--out", required=True, help="dataset path")
    p.set_defaults(func=cmd_data_merge)

    p = dsub.add_parser("mix", help="pool datasets of one level (no frames copied)",
                        description="A pooled dataset over several datasets of the same level; frames are "
                                    "referenced, not copied, and the agent of each episode is kept.")
    p.add_argument("datasets", nargs="+", help="dataset paths")
    p.add_argument("--out", required=True, help="path of the mix")
    p.set_defaults(func=cmd_data_mix)

    p = dsub.add_parser("examples", help="example trajectories for example conditioning",
                        description="For each agent, trajectories from real train layouts that execute each of "
                                    "its legal moves and turns once.")
    p.add_argument("--level", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--agent", default="all", help="agents (default: the 8 paper agents)")
    p.add_argument("--per-agent", type=_positive, default=1, help="examples per agent (default: 1)")
    p.add_argument("--seed", type=_non_negative, default=0)
    p.set_defaults(func=cmd_data_examples)

    p = dsub.add_parser("info", help="describe and verify a dataset",
                        description="Episodes, frames, agents, lengths, unique start states, split, seed range "
                                    "and checksum status of a dataset or mix.")
    p.add_argument("path")
    p.add_argument("--json", action="store_true")
    p.add_argument("--no-verify", action="store_true", help="skip recomputing checksums")
    p.set_defaults(func=cmd_data_info)


#: Flags every training command shares (the fields of ucap.training.LoopConfig).
_LOOP_FLAGS = ("steps", "batch_size", "lr", "warmup", "schedule", "ema", "grad_clip", "precision", "seed",
               "log_every", "val_every", "ckpt_every", "device", "check_replicas", "max_minutes", "snapshot_minutes")


def _add_loop_options(p) -> None:
    """The options of the shared training loop; unset ones take the trainer's (or preset's) default."""
    p.add_argument("--val-data", help="validation dataset (default: every 20th training episode is held out)")
    p.add_argument("--steps", type=_positive, help="total optimisation steps of the run")
    p.add_argument("--batch-size", type=_positive)
    p.add_argument("--lr", type=float)
    p.add_argument("--warmup", type=_non_negative)
    p.add_argument("--schedule", choices=["cosine", "constant"])
    p.add_argument("--ema", type=float, help="EMA decay of the evaluation weights (0 = no EMA)")
    p.add_argument("--grad-clip", type=float, help="gradient norm clip (0 = off)")
    p.add_argument("--precision", choices=["auto", "bf16", "fp32"],
                   help="auto: bf16 autocast where the CPU/GPU runs it fast, else fp32")
    p.add_argument("--seed", type=_non_negative)
    p.add_argument("--log-every", type=_positive)
    p.add_argument("--val-every", type=_positive)
    p.add_argument("--ckpt-every", type=_positive)
    p.add_argument("--device", help="auto (default), cpu or cuda")
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument("--max-minutes", type=float, help="stop (with a checkpoint) after this many minutes of training")
    p.add_argument("--snapshot-minutes", type=_minutes_list,
                   help="comma list of training minutes at which to also save the sampling weights as "
                        "OUT/snapshot-<m>min.pt (learning curves), e.g. 5,10,20,30")
    p.add_argument("--check-replicas", action="store_true",
                   help="each process writes a digest of its final weights (checks that DDP replicas agree)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _minutes_list(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a comma list of minutes, got {text!r}") from None
    if any(v <= 0 for v in values):
        raise argparse.ArgumentTypeError("minutes must be positive")
    return values


def _explicit(args, extra: tuple[str, ...]) -> dict:
    """The training options the user set (the rest keep the config's defaults)."""
    return {k: getattr(args, k) for k in ("val_data", *_LOOP_FLAGS, *extra) if getattr(args, k, None) is not None}


_TRAIN_EXTRA = ("examples", "encoder", "val_batches", "codec", "layout", "text", "goal_loss", "noise_mean",
                "noise_std", "film")


def cmd_train_planner(args) -> None:
    from ucap.planner.train import TrainConfig, apply_preset, train_planner

    explicit = _explicit(args, _TRAIN_EXTRA)
    config = apply_preset(TrainConfig(data=args.data, out=args.out, conditioning=args.conditioning,
                                      preset=args.preset, **explicit), set(explicit))
    print(train_planner(config, resume=args.resume, progress=not args.quiet))


def cmd_sample(args) -> None:
    from ucap.embodiments import get_embodiment
    from ucap.methods import InferenceConfig, load_planner
    from ucap.render import sample_figure, save_png

    inference = InferenceConfig(sampler=args.sampler, nfe=args.nfe, examples=args.examples)
    planner = load_planner(args.planner, inference)
    agent = get_embodiment(args.agent)
    image, mission = sample_figure(planner, args.level or planner.level, agent, args.seed, inference)
    print(save_png(image, args.out))
    print(f"{mission!r}, agent {agent.name}: top row = start + planned frames, "
          "bottom row = start + the expert's true next frames")


_IVD_EXTRA = ("channels", "blocks")


def cmd_train_ivd(args) -> None:
    from ucap.ivd import IVDTrainConfig, train_ivds

    explicit = _explicit(args, _IVD_EXTRA)
    config = IVDTrainConfig(data=args.data, out=args.out, agent=args.agent, **explicit)
    runs = train_ivds(config, resume=args.resume, progress=not args.quiet)
    from ucap.ivd import IVD
    for name, path in runs.items():
        metrics = IVD.load(path).metrics
        acc = metrics.get("val_accuracy")
        print(f"{name:<13} {path}  validation accuracy {acc:.4f}" if acc is not None else f"{name:<13} {path}")


def _controller_factory(args):
    """The method (:class:`ucap.methods.Method`) of --planner/--ivd/--oracle-planner/--expert/--policy."""
    from ucap.methods import InferenceConfig, build_method

    inference = InferenceConfig(sampler=args.sampler, nfe=args.nfe, snap=args.snap, execute=args.execute,
                                precision=args.precision, examples=args.examples)
    return build_method(args.level, planner=args.planner, ivd=args.ivd, policy=args.policy, expert=args.expert,
                        oracle_planner=args.oracle_planner, inference=inference, seed=args.seed)


_IL_EXTRA = ("agent", "channels", "encoder")
ENCODER_HELP = "instruction encoder: minilm (default), words (bag of BabyAI words), t5-small:/local/dir, hash"


def cmd_train_il(args) -> None:
    from ucap.baselines import ILTrainConfig, train_il

    explicit = _explicit(args, _IL_EXTRA)
    print(train_il(ILTrainConfig(data=args.data, out=args.out, variant=args.variant, **explicit),
                   resume=args.resume, progress=not args.quiet))


def cmd_finetune(args) -> None:
    from ucap.finetune import finetune

    print(finetune(args.kind, args.source, args.data, args.agent, args.out, steps=args.steps, preset=args.preset,
                   progress=not args.quiet))


def cmd_evaluate(args) -> None:
    from ucap.envs import get_level
    from ucap.evaluate import evaluate, write_report

    agents = parse_agents(args.agent)
    method = _controller_factory(args)
    budget = args.budget or get_level(args.level).eval_steps
    with tqdm(total=len(agents) * budget, desc=f"evaluate {method.name}", unit="step", disable=args.quiet,
              file=sys.stderr, dynamic_ncols=True) as bar:
        report = evaluate(args.level, agents, method.make, method.name, episodes=args.episodes, budget=budget,
                          seed=args.seed, config=method.config, progress=bar.update)
    if args.out:
        write_report(report, args.out)
    if args.json:
        print(json.dumps(report, indent=2))
        return
    print(f"\n{method.name} on {report['level']}: {args.episodes} test episodes per agent, budget {budget} steps")
    print(f"  {'agent':<13} {'success':>7} {'s.e.':>6} {'reward':>6} {'steps':>6}  plan valid/static/feasible/executed")
    for name, r in report["results"].items():
        diag = r.get("plan_diagnostics")
        extra = (f"  {diag['valid_rate']:.2f}/{diag['static_rate']:.2f}/{diag['feasible_rate']:.2f}/"
                 f"{diag['executed_match_rate']:.2f}") if diag else ""
        steps = f"{r['mean_steps_to_success']:.1f}" if r["mean_steps_to_success"] is not None else "-"
        print(f"  {name:<13} {r['success_rate']:>7.3f} {r['stderr']:>6.3f} {r['mean_reward']:>6.3f} {steps:>6}{extra}")
    print(f"  mean over agents: {report['aggregate']['mean_success_rate']:.3f}")


def cmd_render(args) -> None:
    from ucap.embodiments import get_embodiment
    from ucap.render import render_episode, save_gif

    method = _controller_factory(args)
    images, success = render_episode(args.level, get_embodiment(args.agent), args.seed, method.make(), args.budget)
    print(save_gif(images, args.out))
    print(f"{method.name}, agent {args.agent}, seed {args.seed}: {'success' if success else 'failure'} after "
          f"{len(images) - 1} steps (left: the real grid; right: the plan being executed)")


def _add_method_options(p) -> None:
    p.add_argument("--planner", help="planner run directory (UCAP)")
    p.add_argument("--ivd", help="IVD directory (from `ucap train ivd --agent all`)")
    p.add_argument("--policy", help="imitation-learning policy run directory (from `ucap train il`)")
    p.add_argument("--expert", action="store_true", help="the shortest-path expert")
    p.add_argument("--oracle-planner", action="store_true",
                   help="plan with the expert's true next 3 frames (validates the IVDs and the harness)")
    p.add_argument("--sampler", default="heun", help="heun (default), dpmpp_2m or euler")
    p.add_argument("--nfe", type=_positive, help="network evaluations per plan (default: the sampler's)")
    p.add_argument("--snap", default="none", choices=["none", "project", "feasible"],
                   help="none: round planned codes; project: snap each planned frame to the nearest valid grid; "
                        "feasible: snap the plan to the nearest chain of states the agent reaches one legal action "
                        "at a time (uses the agent's action semantics)")
    p.add_argument("--execute", type=_positive, choices=[1, 2, 3],
                   help="actions run open loop per plan before replanning (default: all 3, the reference)")
    p.add_argument("--examples", help="example trajectories for an example-conditioned planner")
    p.add_argument("--precision", default="auto", choices=["auto", "bf16", "fp32"],
                   help="planner network evaluations: auto = bf16 where the hardware is fast (default)")
    p.add_argument("--budget", type=_positive, help="step budget (default: 18 on 8x8 levels, 102 in the maze)")


def _add_finetune_command(sub) -> None:
    p = sub.add_parser("finetune", help="continue training a pooled model on one agent's data",
                       description=(
                           "Finetune a pooled IL policy or planner on one (unseen) agent's own dataset, with the "
                           "same budget for both (--preset). A heads policy gains a head for the agent; a planner "
                           "also needs that agent's IVD (`ucap train ivd`)."))
    p.add_argument("kind", choices=["il", "planner"])
    p.add_argument("--from", dest="source", required=True, help="the pooled run directory (or checkpoint)")
    p.add_argument("--data", required=True, help="the agent's training dataset")
    p.add_argument("--agent", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--steps", type=_positive, help="finetuning steps (default: the preset's)")
    p.add_argument("--preset", default="quick", choices=["demo", "quick", "paper"],
                   help="finetuning budget: demo 200, quick 1000, paper 20000 steps")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_finetune)


def _add_evaluate_command(sub) -> None:
    p = sub.add_parser("render", help="draw one episode and its plans as a GIF",
                       description="Run one episode with a method and save a GIF: at each step the real grid and "
                                   "the plan being executed, drawn with minigrid's renderer.")
    p.add_argument("--level", required=True)
    p.add_argument("--agent", default="standard")
    p.add_argument("--seed", type=_non_negative, default=0, help="layout seed")
    p.add_argument("--out", required=True, help="GIF file")
    _add_method_options(p)
    p.set_defaults(func=cmd_render)

    p = sub.add_parser("evaluate", help="evaluate a method on the shared test layouts",
                       description=(
                           "Evaluate the expert, the oracle planner + IVDs, or UCAP (planner + IVDs) on the same "
                           "test layouts (never in any training set) with the same step budget, and report per "
                           "agent the success rate with its standard error, mean reward, steps to success and "
                           "plan diagnostics."))
    p.add_argument("--level", required=True)
    p.add_argument("--agent", default="all", help="agent name or id, a comma list, or 'all' (the 8 paper agents)")
    p.add_argument("--episodes", type=_positive, default=512, help="test episodes per agent (default: 512)")
    _add_method_options(p)
    p.add_argument("--seed", type=_non_negative, default=0, help="root of the test seed stream (default: 0)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--out", help="also write the JSON report to this file")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_evaluate)


def _add_train_commands(sub) -> None:
    train = sub.add_parser("train", help="train models (planner, ivd, il)", description="Train ucap models.")
    tsub = train.add_subparsers(dest="train_command", required=True, parser_class=_Parser)
    p = tsub.add_parser("planner", help="train the EDM diffusion planner",
                        description=(
                            "Train the diffusion planner on windows of 4 frames of an expert dataset (plain or "
                            "pooled). --steps is the total length of the run: the same command with --resume "
                            "continues it, and ends with the same weights as an uninterrupted run. Under "
                            "torchrun it trains with DistributedDataParallel."))
    p.add_argument("--data", required=True, help="training dataset (e.g. pooled-train.zarr)")
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--conditioning", default="action-space",
                   choices=["none", "agent-id", "action-space", "example"], help="agent conditioning")
    p.add_argument("--preset", default="default", choices=["default", "wide", "reference", "tiny"],
                   help="network size and hyper-parameters: reference = the paper's (~6M parameters)")
    p.add_argument("--examples", help="example trajectories (needed by --conditioning example)")
    p.add_argument("--encoder", help=ENCODER_HELP)
    p.add_argument("--val-batches", type=_positive, help="batches of the validation loss (default: 8)")
    p.add_argument("--codec", choices=["field", "onehot", "raw"],
                   help="frame representation: field (default) or onehot = generate only the agent's pose and the "
                        "doors, the layout is copied from the current grid; raw = every cell's codes (the reference)")
    p.add_argument("--layout", choices=["stacked", "time"],
                   help="stacked = planned frames on the channels of a 2D U-Net (default); time = 3D U-Net over "
                        "a time axis (the reference)")
    p.add_argument("--text", choices=["planes", "bias"],
                   help="how the instruction enters: bias = projected into the conditioning vector (default, the "
                        "reference); planes = layer-normalised first and also broadcast as input planes")
    p.add_argument("--goal-loss", type=float,
                   help="add a grounding stage whose map of the instruction's object feeds the U-Net, trained "
                        "with this weight to point at the cell each episode ends facing (default 0.1; 0 = off, "
                        "the reference)")
    p.add_argument("--noise-mean", type=float, help="training noise levels: ln(sigma) ~ N(mean, std^2); EDM's "
                                                    "P_mean (default 0.8; the reference: -1.2)")
    p.add_argument("--noise-std", type=float, help="EDM's P_std (default 1.2)")
    p.add_argument("--film", action=argparse.BooleanOptionalAction, default=None,
                   help="condition the U-Net by FiLM, scale and shift (default), or --no-film: an added bias "
                        "(the reference)")
    _add_loop_options(p)
    p.set_defaults(func=cmd_train_planner)

    p = tsub.add_parser("ivd", help="train inverse dynamics models (one per agent)",
                        description=(
                            "Train an agent's inverse dynamics model on every transition of its episodes. With "
                            "--agent all, one IVD for every agent present in the (pooled) dataset, in OUT/<agent>/."))
    p.add_argument("--data", required=True, help="dataset (plain or pooled)")
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--agent", default="all", help="agent name or id, or 'all' (every agent in the data)")
    p.add_argument("--channels", type=_positive, help="convolution width (default: 128)")
    p.add_argument("--blocks", type=_positive, help="residual blocks (default: 1)")
    _add_loop_options(p)
    p.set_defaults(func=cmd_train_ivd)

    p = tsub.add_parser("il", help="train an imitation-learning baseline (sa, union or heads)",
                        description=(
                            "Train a BabyAI-style policy (conv + FiLM on the instruction + MLP) on every transition "
                            "of a dataset: sa = one agent's own action space; union = all 19 primitives with the "
                            "agent as input (its logits are masked to the agent's legal actions when acting); "
                            "heads = a shared trunk with one head per agent."))
    p.add_argument("--variant", required=True, choices=["sa", "union", "heads"])
    p.add_argument("--data", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--agent", help="the agent of an sa policy (default: the only agent in the data)")
    p.add_argument("--channels", type=_positive, help="convolution width (default: 64)")
    p.add_argument("--encoder", help=ENCODER_HELP)
    _add_loop_options(p)
    p.set_defaults(func=cmd_train_il)

    p = sub.add_parser("sample", help="render a real start state and the planner's imagined next frames",
                       description="Plan from a real start state and save a PNG: the start and the planned frames "
                                   "(top), the start and the expert's true next frames (bottom).")
    p.add_argument("--planner", required=True, help="planner run directory or checkpoint")
    p.add_argument("--level", help="level (default: the planner's)")
    p.add_argument("--agent", default="standard")
    p.add_argument("--seed", type=_non_negative, default=0, help="layout seed")
    p.add_argument("--out", required=True, help="PNG file")
    p.add_argument("--sampler", default="heun", help="heun, dpmpp_2m or euler")
    p.add_argument("--nfe", type=_positive, help="network evaluations per plan (default: the sampler's)")
    p.add_argument("--examples", help="example trajectories for an example-conditioned planner")
    p.set_defaults(func=cmd_sample)


def cmd_reproduce(args) -> None:
    from ucap.experiments.reproduce import reproduce

    paths = reproduce(args.what, args.level, args.preset, args.out, seeds=args.seeds, workers=args.workers,
                      ray=args.ray, device=args.device, episodes=args.episodes)
    for path in paths:
        print(path)
    if args.what == "table1":
        print()
        print(paths[0].read_text())


def _add_reproduce_command(sub) -> None:
    p = sub.add_parser("reproduce", help="reproduce the paper: Table 1, Figure 1, success against NFE",
                       description=(
                           "Build (or reuse) every dataset, IVD, planner and baseline a result needs, evaluate "
                           "them on the shared test episodes and write the result into --out. Every stage is "
                           "cached in OUT/stages by the content of its config and inputs: running again after "
                           "an interruption, or with one setting changed, rebuilds only what changed. Presets: "
                           "demo (about 10 minutes on 2 CPU cores, a smoke test), quick (meaningful numbers on "
                           "2 CPU cores, 1 to 1.5 hours for 2 seeds), paper (the reference's sizes and 4 seeds, "
                           "for GPUs). Independent stages run in parallel (--workers, or a Ray cluster)."))
    p.add_argument("what", choices=["table1", "figure1", "nfe"],
                   help="table1: every method on agents 0-5 and 6-7; figure1: agent conditioning for the "
                        "standard agent, plus positive transfer; nfe: success against network evaluations")
    p.add_argument("--level", default="goto-distractor",
                   help="goto-distractor (default) or goto-distractor-large (the maze), or goto")
    p.add_argument("--preset", default="demo", choices=["demo", "quick", "paper"])
    p.add_argument("--seeds", type=_positive, help="training seeds (default: the preset's: 1, 2, 4)")
    p.add_argument("--out", required=True, help="results directory (also holds the stage cache)")
    p.add_argument("--workers", type=_positive, default=1,
                   help="local worker processes for independent stages (default: 1; each gets cores/workers "
                        "torch threads)")
    p.add_argument("--ray", metavar="ADDRESS",
                   help="run stages on a Ray cluster instead ('auto', 'ray://host:10001', or 'local'); needs "
                        "pip install 'ucap[ray]' and a file system every node sees")
    p.add_argument("--device", default="auto", help="auto (default), cpu or cuda")
    p.add_argument("--episodes", type=_positive, help="test episodes per agent (default: the preset's)")
    p.set_defaults(func=cmd_reproduce)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="ucap", description=(
        "Universal cross-agent policies on BabyAI GoTo levels: embodiments, levels, "
        "the shortest-path expert, expert datasets, the diffusion planner, IVDs, IL baselines, one evaluation "
        "harness, and `ucap reproduce` for the paper's Table 1 and Figure 1."))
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

    _add_data_commands(sub)
    _add_train_commands(sub)
    _add_evaluate_command(sub)
    _add_finetune_command(sub)
    _add_reproduce_command(sub)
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
