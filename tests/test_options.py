"""The config dataclasses are the only source of options: the CLI is checked against them."""

from __future__ import annotations

import argparse

import pytest

from ucap.act.methods import INFERENCE_PRESETS, InferenceConfig
from ucap.act.snap import SNAPS
from ucap.cli import build_parser, main
from ucap.core.options import cli_fields, default_text, flag_name
from ucap.data.generate import GenerationConfig
from ucap.models.dynamics import DynamicsTrainConfig
from ucap.models.il import VARIANTS
from ucap.models.planner.edm import SAMPLERS
from ucap.train.il import ILTrainConfig
from ucap.train.ivd import IVDTrainConfig
from ucap.train.planner import TrainConfig

#: (sub-command path, the config it is generated from, options of the command that are not config fields)
COMMANDS = [
    (("train", "planner"), TrainConfig, {"--resume", "--quiet"}),
    (("train", "ivd"), IVDTrainConfig, {"--resume", "--quiet"}),
    (("train", "il"), ILTrainConfig, {"--resume", "--quiet"}),
    (("train", "dynamics"), DynamicsTrainConfig, {"--quiet"}),
    (("evaluate",), InferenceConfig, {"--level", "--agent", "--episodes", "--planner", "--ivd", "--policy", "--expert",
                                      "--oracle-planner", "--grounded-path", "--learned-path", "--dynamics-model",
                                      "--inference", "--budget", "--seed", "--split", "--json", "--out", "--force",
                                      "--quiet"}),
    (("render",), InferenceConfig, {"--level", "--agent", "--seed", "--out", "--planner", "--ivd", "--policy",
                                    "--expert", "--oracle-planner", "--grounded-path", "--learned-path",
                                    "--dynamics-model", "--inference", "--budget", "--force"}),
    (("data", "generate"), GenerationConfig, {"--out", "--workers", "--shard", "--preset", "--quiet"}),
]


def subparser(path: tuple[str, ...]) -> argparse.ArgumentParser:
    parser = build_parser()
    for name in path:
        action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        parser = action.choices[name]
    return parser


def options_of(parser) -> dict[str, argparse.Action]:
    """A command's own options (every command also takes --help and --embodiments)."""
    return {a.option_strings[0]: a for a in parser._actions
            if a.option_strings and a.dest not in ("help", "embodiments")}


@pytest.mark.parametrize("path,config,extra", COMMANDS, ids=lambda v: " ".join(v) if isinstance(v, tuple) else None)
def test_every_config_field_is_an_option_and_nothing_else(path, config, extra):
    flags = set(options_of(subparser(path)))
    assert flags == {flag_name(f.name) for f in cli_fields(config)} | extra


@pytest.mark.parametrize("path,config,extra", COMMANDS, ids=lambda v: " ".join(v) if isinstance(v, tuple) else None)
def test_help_shows_the_dataclass_defaults(path, config, extra):
    options = options_of(subparser(path))
    for f in cli_fields(config):
        action = options[flag_name(f.name)]
        if not action.required and path != ("data", "generate"):
            assert f"(default: {default_text(f)})" in action.help, f.name


def test_choices_are_the_module_constants():
    evaluate = options_of(subparser(("evaluate",)))
    assert tuple(evaluate["--sampler"].choices) == tuple(SAMPLERS)
    assert tuple(evaluate["--snap"].choices) == tuple(SNAPS)
    assert tuple(options_of(subparser(("train", "il")))["--variant"].choices) == VARIANTS


def parse(*argv):
    return build_parser().parse_args(list(argv))


def test_unset_options_keep_the_dataclass_defaults():
    from ucap.cli import _inference
    from ucap.core.options import explicit

    args = parse("train", "il", "--data", "d", "--out", "o")
    assert ILTrainConfig(**explicit(args, ILTrainConfig)) == ILTrainConfig(data="d", out="o")
    args = parse("train", "planner", "--data", "d", "--out", "o", "--lr", "3e-4", "--no-film")
    assert explicit(args, TrainConfig) == {"data": "d", "out": "o", "lr": 3e-4, "film": False}
    lists = explicit(parse("train", "planner", "--data", "d", "--out", "o", "--snapshot-steps", "250,500",
                           "--snapshot-minutes", "2.5"), TrainConfig)  # each list keeps its field's number type
    assert lists["snapshot_steps"] == (250, 500) and all(type(k) is int for k in lists["snapshot_steps"])
    assert lists["snapshot_minutes"] == (2.5,)
    assert _inference(parse("evaluate", "--level", "goto", "--expert")) == InferenceConfig()
    reference = _inference(parse("evaluate", "--level", "goto", "--expert", "--inference", "reference", "--nfe", "9"))
    assert reference == INFERENCE_PRESETS["reference"].with_overrides(nfe=9)
    maze = ("evaluate", "--level", "goto-distractor-large", "--expert")  # efficient is the level's measured best
    assert _inference(parse(*maze)) == InferenceConfig(nfe=20, candidates=1, snap="reach")
    assert _inference(parse(*maze, "--nfe", "10")) == InferenceConfig(candidates=1, snap="reach")  # an option given wins
    assert _inference(parse(*maze, "--inference", "reference")) == INFERENCE_PRESETS["reference"]


@pytest.mark.parametrize("argv,needle", [
    (["train", "il", "--data", "d", "--out", "o", "--lr", "nan"], "--lr"),
    (["train", "il", "--data", "d", "--out", "o", "--ema", "2"], "--ema"),
    (["train", "planner", "--data", "d", "--out", "o", "--steps", "0"], "--steps"),
    (["evaluate", "--level", "goto", "--expert", "--nfe", "0"], "--nfe"),
    (["evaluate", "--level", "goto", "--expert", "--snap", "magic"], "--snap"),
])
def test_out_of_range_options_are_one_line_errors(argv, needle, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert exit_.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("ucap: error:") and needle in lines[0]


def test_a_command_builds_only_its_own_options():
    parser = build_parser("agents")
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    assert options_of(action.choices["agents"]) == {"--json": options_of(action.choices["agents"])["--json"]}
    assert not options_of(action.choices["train"])  # listed with its help, not built


@pytest.mark.parametrize("name", ["demo", "quick", "paper"])
def test_every_run_scale_builds_valid_configs(name):
    from ucap.experiments.presets import get_preset
    from ucap.experiments.reproduce import check_preset

    check_preset(get_preset(name))


def test_a_preset_with_a_wrong_field_fails_before_any_stage():
    from ucap.core.errors import UcapError
    from ucap.experiments.presets import get_preset
    from ucap.experiments.reproduce import check_preset

    scale = get_preset("demo")
    with pytest.raises(UcapError, match="unknown fields: stpes"):
        check_preset(scale.with_overrides(planner={**scale.planner, "stpes": 3}))
    with pytest.raises(UcapError, match="unknown codec 'jpeg'"):
        check_preset(scale.with_overrides(ivd=scale.ivd, planner={**scale.planner, "codec": "jpeg"}))


def test_finetune_has_a_device_and_a_missing_gpu_is_one_line(monkeypatch, capsys):
    import torch

    assert options_of(subparser(("finetune",)))["--device"].help.endswith("(default: auto)")  # FinetuneOptions
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    code = main(["finetune", "il", "--from", "nowhere", "--data", "d.zarr", "--agent", "wsad", "--out", "o",
                 "--device", "cuda"])
    lines = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and len(lines) == 1 and "--device cuda was requested but no CUDA GPU is available" in lines[0]
