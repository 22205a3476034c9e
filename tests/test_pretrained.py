"""Pretrained models: conversion, the pretrained: names, checksums, the shipped set, and load_agent."""

import json
import subprocess
import sys

import gymnasium
import pytest
import torch

import ucap
import ucap.core.pretrained as pretrained
from ucap.act.planner import Planner
from ucap.core.embodiments import get_embodiment
from ucap.core.errors import UcapError
from ucap.core.runtime import load_checkpoint
from ucap.data import GenerationConfig, generate, write_mix
from ucap.experiments.pretrained import LIMIT, stages, write_set
from ucap.models.il import Policy
from ucap.models.ivd import IVD, load_ivds
from ucap.train.il import ILTrainConfig, train_il
from ucap.train.ivd import IVDTrainConfig, train_ivds
from ucap.train.planner import TrainConfig, apply_preset, train_planner
from ucap.world.seeds import split_seeds

torch.set_num_threads(1)
SHIPPED = "pretrained:goto-distractor"
AGENTS = ("standard", "no_left", "no_right", "diagonal", "wsad", "dir8", "left_right", "all_diagonal")


# --- converting tiny runs into a set --------------------------------------------------------

@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A tiny planner, two IVDs and a union policy (a few steps each: only their files matter here)."""
    root = tmp_path_factory.mktemp("runs")
    paths = [generate(GenerationConfig("goto-distractor", a, 24, block_size=24), root / f"{a}.zarr", workers=1)
             for a in ("standard", "wsad")]
    pooled = str(write_mix(paths, root / "pooled.zarr"))
    common = dict(data=pooled, steps=4, batch_size=16, log_every=2, val_every=4, ckpt_every=4, precision="fp32")
    planner = TrainConfig(**common, out=str(root / "planner"), preset="tiny", encoder="hash", val_batches=1)
    train_planner(apply_preset(planner, {*common, "preset", "encoder", "val_batches"}), progress=False)
    train_ivds(IVDTrainConfig(**common, out=str(root / "ivd"), channels=8), progress=False)
    train_il(ILTrainConfig(**common, out=str(root / "policy"), encoder="hash", channels=8), progress=False)
    return root


@pytest.fixture
def tiny_set(runs, tmp_path, monkeypatch):
    """The runs shipped as ``pretrained:tiny`` in a private package directory."""
    monkeypatch.setattr(pretrained, "ROOT", tmp_path)
    files = {"planner/best.pt": runs / "planner", "policy/best.pt": runs / "policy",
             "ivd/standard/best.pt": runs / "ivd" / "standard", "ivd/wsad/best.pt": runs / "ivd" / "wsad"}
    write_set(files, tmp_path / "tiny", level="goto-distractor")
    return tmp_path / "tiny"


def _fp16_rounded(weights: dict) -> dict:
    return {k: v.half().float() if v.is_floating_point() else v for k, v in weights.items()}


def test_converted_files_are_fp16_and_load_as_fp32_networks(runs, tiny_set):
    manifest = json.loads((tiny_set / "manifest.json").read_text())
    assert manifest["dtype"] == "float16" and set(manifest["files"]) == {
        "planner/best.pt", "policy/best.pt", "ivd/standard/best.pt", "ivd/wsad/best.pt"}
    saved = torch.load(tiny_set / "planner" / "best.pt", weights_only=True)
    assert {t.dtype for t in saved["ema"].values() if t.is_floating_point()} == {torch.float16}
    assert saved["text"].dtype == torch.float16 and "model" not in saved and "optimizer" not in saved
    pairs = [(Planner.load(runs / "planner").denoiser, Planner.load("pretrained:tiny").denoiser),
             (Policy.load(runs / "policy").net, Policy.load("pretrained:tiny").net),
             (IVD.load(runs / "ivd" / "wsad").net, load_ivds("pretrained:tiny")[get_embodiment("wsad").id].net)]
    for original, shipped in pairs:
        assert {p.dtype for p in shipped.parameters()} == {torch.float32}
        expected = _fp16_rounded(original.state_dict())
        for key, value in shipped.state_dict().items():
            assert torch.equal(value, expected[key]), key
    assert Planner.load("pretrained:tiny").level == "goto-distractor"
    assert sorted(load_ivds("pretrained:tiny")) == sorted(get_embodiment(a).id for a in ("standard", "wsad"))


def test_unknown_names_and_damaged_files_are_clear_errors(tiny_set):
    with pytest.raises(UcapError, match="unknown pretrained model 'pretrained:nope'.*pretrained:tiny"):
        Planner.load("pretrained:nope")
    with pytest.raises(UcapError, match="unknown pretrained model"):
        load_ivds("pretrained:../tiny")
    assert pretrained.resolve("runs/planner", "planner") == "runs/planner"  # other paths pass through
    file = tiny_set / "ivd" / "wsad" / "best.pt"
    data = bytearray(file.read_bytes())
    data[len(data) // 2] ^= 1
    file.write_bytes(bytes(data))
    with pytest.raises(UcapError, match="ivd/wsad/best.pt does not match its SHA-256"):
        load_ivds("pretrained:tiny")
    Policy.load("pretrained:tiny")  # only the files a loader reads are checked
    file.unlink()
    with pytest.raises(UcapError, match="ivd/wsad/best.pt is missing"):
        ucap.load_agent("pretrained:tiny", embodiment="wsad")


def test_a_set_over_the_size_limit_is_refused(runs, tmp_path, monkeypatch):
    monkeypatch.setattr("ucap.experiments.pretrained.LIMIT", 1000)
    with pytest.raises(UcapError, match="over the"):
        write_set({"policy/best.pt": runs / "policy"}, tmp_path / "big")


def test_build_trains_the_stages_of_the_quick_table1_pipeline():
    """So `ucap reproduce table1 --preset quick --out WORK` reuses them, and they are the README's models."""
    from ucap.experiments.graph import Builder
    from ucap.experiments.presets import get_preset
    from ucap.experiments.stages import closure
    from ucap.experiments.table1 import all_stages, table1_stages

    table1 = {s.key for s in closure(all_stages(table1_stages(Builder("goto-distractor", get_preset("quick")), 2)))}
    parts = stages("goto-distractor")
    assert set(parts) == {"planner/best.pt", "policy/best.pt", "dynamics/dynamics.json",
                          *(f"ivd/{a}/best.pt" for a in AGENTS)}
    assert {s.key for s in parts.values()} <= table1


# --- the shipped set ---------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["goto-distractor", "goto-distractor-large"])
def test_the_shipped_set_is_complete_small_and_intact(name):
    """Each level's set: every file of today's quick pipeline, the planner distilled into one network
    evaluation, and `ucap info` saying so, with the commit and the stage of each file."""
    from ucap.eval.info import describe

    manifest = pretrained.manifest(name)
    assert manifest["level"] == name and manifest["preset"] == "quick"
    assert set(manifest["files"]) == {"planner/best.pt", "policy/best.pt", "dynamics/dynamics.json",
                                      *(f"ivd/{a}/best.pt" for a in AGENTS)}
    assert manifest["total_bytes"] <= LIMIT
    pretrained.verify(name)
    ckpt = load_checkpoint(pretrained.ROOT / name / "planner" / "best.pt", "ucap-planner")
    assert json.loads(ckpt["train_config"])["conditioning"] == "action-space"
    assert manifest["stages"]["planner/best.pt"]["stage"].startswith("distill-")
    info = describe(f"pretrained:{name}")
    assert info["config"]["commit"] and info["models"]["planner"]["distilled"]["network_evaluations_per_plan"] == 1
    assert info["models"]["dynamics"]["kind"] == "learned dynamics"
    assert all(model["stage"]["stage"] for model in info["models"].values())


def _episode(env, agent, seed: int, pass_env: bool) -> tuple[bool, set[int]]:
    obs, _ = env.reset(seed=seed)
    if not pass_env:
        agent.reset()
    actions = set()
    while True:
        action = agent.act(obs, env) if pass_env else agent.act(obs)
        actions.add(action)
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            return info["success"], actions


SEEDS = split_seeds("goto-distractor", "test", 10)


def test_the_expert_through_load_agent_solves_every_episode():
    env = gymnasium.make("ucap/GoToDistractor-v0", agent="dir8")
    agent = ucap.load_agent(expert=True, embodiment="dir8")
    results = [_episode(env, agent, seed, pass_env=True) for seed in SEEDS]  # new episodes detected from env
    assert all(success for success, _ in results)
    with pytest.raises(UcapError, match="act\\(obs, env\\)"):
        agent.act(env.reset(seed=0)[0])


@pytest.mark.parametrize("pass_env", [False, True])
def test_the_pretrained_ucap_agent_in_a_gymnasium_loop(pass_env, capsys):
    env = gymnasium.make("ucap/GoToDistractor-v0", agent="wsad")
    agent = ucap.load_agent(SHIPPED, embodiment="wsad")
    results = [_episode(env, agent, seed, pass_env) for seed in SEEDS]
    assert capsys.readouterr().err == ""  # the distilled planner plans at its own NFE, with no note
    assert sum(success for success, _ in results) >= 6
    assert set().union(*(actions for _, actions in results)) <= get_embodiment("wsad").action_set
    assert agent.name == "ucap" and agent.diagnostics.planned > 0


def test_the_pretrained_policy_and_planner_directories_through_load_agent():
    env = gymnasium.make("ucap/GoToDistractor-v0", agent="diagonal")
    policy = ucap.load_agent(policy=SHIPPED, embodiment="diagonal")
    results = [_episode(env, policy, seed, pass_env=False) for seed in SEEDS[:5]]
    assert policy.name == "il-union"
    assert set().union(*(actions for _, actions in results)) <= get_embodiment("diagonal").action_set
    root = pretrained.ROOT / "goto-distractor"
    planner = ucap.load_agent(root / "planner", ivd=root / "ivd", dynamics_model=root / "dynamics",
                              embodiment="diagonal")
    assert planner.act(env.reset(seed=SEEDS[0])[0]) in get_embodiment("diagonal").action_set
    with pytest.raises(UcapError, match="acts for 'diagonal'"):
        planner.act(*_reset("wsad"))


def _reset(agent):
    env = gymnasium.make("ucap/GoToDistractor-v0", agent=agent)
    return env.reset(seed=0)[0], env


def test_the_quick_start_gif(tmp_path):
    from ucap.cli import main

    out = tmp_path / "wsad.gif"
    assert main(["render", "--level", "goto-distractor", "--agent", "wsad", "--seed", "3", "--planner", SHIPPED,
                 "--ivd", SHIPPED, "--out", str(out)]) in (0, None)
    assert out.stat().st_size > 0


def test_import_ucap_stays_light():
    code = "import sys, ucap; assert 'torch' not in sys.modules; assert callable(ucap.load_agent)"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
