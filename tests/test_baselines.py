"""Imitation-learning baselines: every variant learns, routes agents to their own actions, evaluates."""

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from ucap.act.methods import Controller, PolicyController, build_method
from ucap.core.embodiments import get_embodiment
from ucap.core.errors import UcapError
from ucap.core.runtime import load_checkpoint, save_checkpoint
from ucap.data import GenerationConfig, generate, open_dataset, write_mix
from ucap.eval.evaluate import evaluate_agent
from ucap.models.il import Policy
from ucap.train.il import ILTrainConfig, train_il

torch.set_num_threads(1)
AGENTS = ("standard", "wsad", "dir8")


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("il")
    paths = {a: generate(GenerationConfig("goto-distractor", a, 200, block_size=100), root / f"{a}.zarr", workers=1)
             for a in AGENTS}
    return {"root": root, "paths": paths, "pooled": write_mix(list(paths.values()), root / "pooled.zarr")}


def _config(datasets, out, **kw):
    base = dict(data=str(datasets["pooled"]), out=str(out), encoder="hash", steps=300, batch_size=128, channels=32,
                lr=3e-3, val_every=300, ckpt_every=300, precision="fp32", augment="none")
    base.update(kw)
    return ILTrainConfig(**base)


#: Enough for the grounding stage (0.96 of final frames' cells found) and one agent's policy (0.77 above random);
#: the pooled policies of three agents need the 300 steps.
SHORT = dict(steps=100, val_every=100, ckpt_every=100)


@pytest.fixture(scope="module")
def trained(data, tmp_path_factory):
    root = tmp_path_factory.mktemp("il-runs")
    return {v: train_il(_config(data, root / v, variant=v, goal_loss=0.0), progress=False)
            for v in ("union", "heads")} | {
        "grounded": train_il(_config(data, root / "grounded", variant="union", goal_loss=0.5, augment="colors+types",
                                     **SHORT), progress=False)} | {
        "sa": train_il(_config(data, root / "sa", variant="sa", data=str(data["paths"]["wsad"]), goal_loss=0.0,
                               **SHORT), progress=False)}


class _Random:
    name, diagnostics = "random", None

    def __init__(self, seed=0):
        self.rng = np.random.default_rng(seed)

    def begin(self, envs, obs):
        self.actions = envs[0].unwrapped.embodiment.actions

    def act(self, envs, obs, active):
        return self.rng.choice(self.actions, size=len(envs))


@pytest.mark.parametrize("variant", ["union", "heads", "sa"])
def test_every_variant_beats_a_random_policy_on_its_training_layouts(trained, data, variant):
    policy = Policy.load(trained[variant])
    method = build_method("goto-distractor", policy=trained[variant])
    assert method.name == f"il-{variant}" and method.config["variant"] == variant
    assert isinstance(method.make(), Controller) and method.make().diagnostics is None
    for name in (["wsad"] if variant == "sa" else AGENTS):
        seeds = open_dataset(data["paths"][name]).seeds[:64].tolist()
        learned = evaluate_agent("goto-distractor", name, PolicyController(policy), seeds, budget=18)
        random = evaluate_agent("goto-distractor", name, _Random(), seeds, budget=18)
        assert learned["success_rate"] > random["success_rate"] + 0.2, (name, learned, random)


@pytest.mark.parametrize("variant", ["union", "heads"])
def test_each_agent_gets_only_its_own_actions(trained, data, variant):
    policy = Policy.load(trained[variant])
    from ucap.world.envs import make_env
    for name in AGENTS:
        env = make_env("goto-distractor", name)
        frames, missions = [], []
        for seed in range(20):
            obs, _ = env.reset(seed=seed)
            frames.append(obs["image"])
            missions.append(obs["mission"])
        actions = policy.act(np.stack(frames), missions, name)
        assert set(actions.tolist()) <= get_embodiment(name).action_set


def test_heads_policy_borrows_the_closest_head_for_an_unseen_agent(trained):
    from ucap.models.il import borrowed_head
    policy = Policy.load(trained["heads"])
    unseen = get_embodiment("left_right")  # not among the trained agents
    head = borrowed_head(policy.net.config, unseen)
    shared = {h: len(set(a) & unseen.action_set) for h, a in policy.net.config.agents.items()}
    assert shared[head] == max(shared.values())
    frames = np.zeros((4, 8, 8, 3), np.uint8) + 1
    assert set(policy.act(frames, ["go to the red ball"] * 4, unseen).tolist()) <= unseen.action_set
    # The union policy accepts any agent (masked to its legal actions).
    union = Policy.load(trained["union"])
    assert union.act(frames[:1], ["go to the red ball"], "left_right")[0] in get_embodiment("left_right").action_set


def test_il_resume_and_errors(data, tmp_path):
    cfg = _config(data, tmp_path / "r", variant="heads", steps=6, ckpt_every=3, val_every=3)
    full = train_il(_config(data, tmp_path / "full", variant="heads", steps=6, ckpt_every=3, val_every=3),
                    progress=False)
    train_il(cfg, progress=False, stop_at=3)
    resumed = train_il(cfg, resume=True, progress=False)
    a, b = (load_checkpoint(p / "last.pt", "ucap-il")["model"] for p in (full, resumed))
    assert all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(UcapError, match="--resume"):
        train_il(cfg, progress=False)
    with pytest.raises(UcapError, match="--agent"):
        train_il(_config(data, tmp_path / "sa", variant="sa"), progress=False)


def _plateau(validations, metric):
    """Where a run with patience 1 stops, and the step it keeps: the first validation that does not improve."""
    best = validations[0]
    for r in validations[1:]:
        if r[metric] > best[metric]:
            return r["step"], best["step"]
        best = r
    return validations[-1]["step"], best["step"]


def test_the_validation_error_counts_wrong_actions_and_decides_the_plateau_and_kept_weights(data, tmp_path):
    kept = {}
    for select, metric in (("error", "val_error"), ("loss", "val_loss")):
        out = train_il(_config(data, tmp_path / select, variant="sa", data=str(data["paths"]["wsad"]), steps=200,
                               val_every=20, ckpt_every=20, val_batches=100, patience=1, select=select),
                       progress=False)
        validations = [r for r in map(json.loads, (out / "log.jsonl").read_text().splitlines()) if "val_error" in r]
        last, best = (load_checkpoint(out / f"{name}.pt", "ucap-il") for name in ("last", "best"))
        assert (last["step"], best["step"]) == _plateau(validations, metric)
        kept[select] = best["step"], validations
        # the error: the share of the held-out episodes' actions (every 20th episode) the kept policy gets wrong
        policy, ds = Policy.load(out), open_dataset(data["paths"]["wsad"])
        wrong = seen = 0
        for i in range(0, ds.num_episodes, 20):
            episode = ds.episode(i)
            acted = policy.act(episode["frames"][:-1], [episode["mission"]] * len(episode["actions"]), "wsad")
            wrong, seen = wrong + int((acted != episode["actions"]).sum()), seen + len(acted)
        assert best["metrics"]["val_error"] == pytest.approx(wrong / seen)
    # Both runs follow one curve (same seed and data; only where they stop differs): on the longer log, each kept
    # the step its own metric picks, so the option decides wherever the metrics disagree (whether they do on this
    # data depends on the CPU's arithmetic: they agreed on an AVX-512 machine, not on an AVX2 one)
    longer = max((v for _, v in kept.values()), key=len)
    assert kept["error"][0] == _plateau(longer, "val_error")[1] and kept["loss"][0] == _plateau(longer, "val_loss")[1]


def test_resuming_an_il_run_from_before_the_selection_option_keeps_the_loss(data, tmp_path):
    cfg = _config(data, tmp_path / "old", variant="heads", steps=6, ckpt_every=3, val_every=3, select="loss")
    train_il(cfg, progress=False, stop_at=3)
    last = load_checkpoint(cfg.out + "/last.pt", "ucap-il")
    saved = json.loads(last["train_config"])
    del saved["select"]  # a run saved before the option existed
    old = {k: v for k, v in last.items() if k not in ("sha256", "sealed")}  # written before content digests
    torch.save({**old, "train_config": json.dumps(saved)}, cfg.out + "/last.pt")
    with pytest.raises(UcapError, match="--select loss"):
        train_il(replace(cfg, select="error"), resume=True, progress=False)
    train_il(cfg, resume=True, progress=False)


def test_the_grounding_stage_finds_the_instructions_object(trained, data):
    """Trained on the cell the expert went to, with relabelled colours and types, its goal map's argmax is
    that cell in most final frames (chance: about 1 in 4 objects)."""
    policy = Policy.load(trained["grounded"])
    assert policy.net.config.grounding and not Policy.load(trained["union"]).net.config.grounding
    ds = open_dataset(data["pooled"])
    episodes = [ds.episode(i) for i in range(0, ds.num_episodes, 8)]
    frames = np.stack([e["frames"][-1] for e in episodes])
    goals = ds.final_front_cells()[::8]
    text = torch.from_numpy(policy.text.lookup([e["mission"] for e in episodes]))
    with torch.no_grad():
        policy.net.features(torch.from_numpy(frames), text, torch.tensor([e["agent"] for e in episodes]))
    hits = (policy.net.goal_logits.flatten(1).argmax(1).numpy() == goals).mean()
    assert hits > 0.6, hits


def test_il_refuses_validation_data_of_another_level(data, tmp_path):
    other = generate(GenerationConfig("goto", "standard", 4, split="val", block_size=4), tmp_path / "goto.zarr",
                     workers=1)
    with pytest.raises(UcapError, match="validation data is from goto"):
        train_il(_config(data, tmp_path / "r", val_data=str(other)), progress=False)


def test_policy_load_refuses_weights_that_do_not_fit_its_config(trained, tmp_path):
    import json

    ckpt = load_checkpoint(trained["union"] / "best.pt", "ucap-il")
    config = json.loads(ckpt["policy_config"])
    save_checkpoint(tmp_path / "wider.pt", {**ckpt, "policy_config": json.dumps({**config, "channels": 2 * config["channels"]})})
    with pytest.raises(UcapError, match="do not fit the policy config"):
        Policy.load(tmp_path / "wider.pt")


def test_finetuning_a_heads_policy_without_replay_adds_only_the_new_agents_head(trained, tmp_path):
    from ucap.train.finetune import finetune

    lr_data = generate(GenerationConfig("goto-distractor", "left_right", 120, block_size=120),
                       tmp_path / "left_right.zarr", workers=1)
    out = finetune("il", trained["heads"], lr_data, "left_right", tmp_path / "ft", steps=40, progress=False,
                   replay=None)
    before = load_checkpoint(trained["heads"] / "best.pt", "ucap-il")["ema"]
    after = load_checkpoint(out / "best.pt", "ucap-il")["ema"]
    new = str(get_embodiment("left_right").id)
    assert f"heads.{new}.weight" in after and f"heads.{new}.weight" not in before
    for key in before:
        if key.startswith("heads."):  # the other agents' heads got no gradient
            assert torch.equal(before[key], after[key]), key
    assert not torch.equal(before["stem.0.weight"], after["stem.0.weight"])  # the trunk did learn
    policy = Policy.load(out)
    actions = policy.act(np.zeros((2, 8, 8, 3), np.uint8) + 1, ["go to the red ball"] * 2, "left_right")
    assert set(actions.tolist()) <= get_embodiment("left_right").action_set
    with pytest.raises(UcapError, match="no episodes of agent"):
        finetune("il", trained["heads"], lr_data, "wsad", tmp_path / "ft2", steps=2, progress=False)


def test_finetuning_with_replay_trains_on_the_source_data_and_the_new_agent(trained, data, tmp_path):
    from ucap.data import open_dataset
    from ucap.train.finetune import finetune

    lr_data = generate(GenerationConfig("goto-distractor", "left_right", 60, block_size=60),
                       tmp_path / "left_right.zarr", workers=1)
    out = finetune("il", trained["heads"], lr_data, "left_right", tmp_path / "ft", steps=20, progress=False)
    mix = open_dataset(tmp_path / "ft-replay.zarr")  # the source run's own training data, replayed
    assert set(mix.agents.tolist()) == set(open_dataset(data["pooled"]).agents.tolist()) | {
        get_embodiment("left_right").id}
    before = load_checkpoint(trained["heads"] / "best.pt", "ucap-il")["ema"]
    after = load_checkpoint(out / "best.pt", "ucap-il")["ema"]
    assert not torch.equal(before["heads.0.weight"], after["heads.0.weight"])  # the replayed agents train too
    config = json.loads(load_checkpoint(out / "last.pt", "ucap-il")["train_config"])
    assert (config["focus"], config["replay_fraction"]) == ("left_right", 0.5)
    # ... and it is what the batches hold: the finetuning run's own config, its own batch stream
    from dataclasses import fields

    from ucap.train.il import il_run
    own = {f.name for f in fields(ILTrainConfig)}
    probe, _ = il_run(ILTrainConfig(**{**{k: v for k, v in config.items() if k in own}, "out": str(tmp_path / "p")}))
    batches = probe.batches(0)
    agents = np.concatenate([next(batches)["agent"] for _ in range(3)])
    replayed = (agents != get_embodiment("left_right").id).mean()
    assert replayed == 0.5 and len(set(agents.tolist())) > 2  # half from the pooled agents, all of them there
    # replaying the agent's own data keeps nothing more: the run finetunes on that data alone
    again = finetune("il", trained["heads"], lr_data, "left_right", tmp_path / "ft2", steps=2, progress=False,
                     replay=lr_data)
    assert json.loads(load_checkpoint(again / "last.pt", "ucap-il")["train_config"])["focus"] is None
    assert not (tmp_path / "ft2-replay.zarr").exists()


def test_finetuning_a_policy_saved_before_the_grounding_stage(data, tmp_path):
    """A policy saved before --goal-loss and --augment existed (the paper's network, its train_config without
    those keys) finetunes as the network it is, not with today's defaults."""
    from ucap.core.runtime import save_checkpoint
    from ucap.train.finetune import finetune

    old = train_il(_config(data, tmp_path / "old", steps=2, channels=64, goal_loss=0.0, val_every=2, ckpt_every=2),
                   progress=False)
    ckpt = load_checkpoint(old / "best.pt", "ucap-il")
    saved = json.loads(ckpt["train_config"])
    for key in ("goal_loss", "augment", "patience"):
        del saved[key]
    save_checkpoint(old / "best.pt", {**{k: v for k, v in ckpt.items() if k != "tensor_sha256"},
                                      "train_config": json.dumps(saved)})
    lr_data = generate(GenerationConfig("goto-distractor", "left_right", 60, block_size=60),
                       tmp_path / "left_right.zarr", workers=1)
    out = finetune("il", str(old), lr_data, "left_right", tmp_path / "ft", steps=2, progress=False, replay=None)
    policy = Policy.load(out)
    assert not policy.net.config.grounding and policy.net.config.channels == 64
    config = json.loads(load_checkpoint(out / "last.pt", "ucap-il")["train_config"])
    assert (config["goal_loss"], config["augment"]) == (0.0, "none")


def test_finetuning_a_planner(data, tmp_path):
    from ucap.models.planner.checkpoint import load_checkpoint as load_planner
    from ucap.train.finetune import LR_SCALE, finetune
    from ucap.train.planner import TrainConfig, train_planner

    pooled = train_planner(TrainConfig(data=str(data["pooled"]), out=str(tmp_path / "p"), preset="tiny", steps=3,
                                       batch_size=16, encoder="hash", precision="fp32", ckpt_every=3,
                                       snapshot_steps=(2, 3), snapshot_minutes=(30,)),
                           progress=False)
    out = finetune("planner", pooled, data["paths"]["wsad"], "wsad", tmp_path / "pft", steps=2, progress=False)
    # only the source's snapshots this run reaches: none named for a step or minute it never saw
    assert sorted(p.name for p in out.glob("snapshot-*.pt")) == ["snapshot-step2.pt"]
    a, b = load_planner(pooled / "best.pt"), load_planner(out / "best.pt")
    assert a["planner_config"] == b["planner_config"]
    assert any(not torch.equal(a["ema"][k], b["ema"][k]) for k in a["ema"])
    with pytest.raises(UcapError, match="own dataset"):  # without replay: the agent's data alone
        finetune("planner", pooled, data["pooled"], "wsad", tmp_path / "pft2", steps=2, progress=False, replay=None)
    # with replay, a training agent's own dataset is already in the replayed data: the run focuses on it there
    config = json.loads(load_planner(out / "last.pt")["train_config"])
    assert (config["data"], config["focus"], config["replay_fraction"]) == (str(data["pooled"]), "wsad", 0.75)
    # at a small share of the pooled run's peak learning rate, unless told otherwise
    pooled_lr = json.loads(load_planner(pooled / "last.pt")["train_config"])["lr"]
    assert config["lr"] == pytest.approx(LR_SCALE["planner"] * pooled_lr) and LR_SCALE["planner"] < 1
    told = finetune("planner", pooled, data["paths"]["wsad"], "wsad", tmp_path / "pft3", steps=1, progress=False,
                    lr=pooled_lr)
    assert json.loads(load_planner(told / "last.pt")["train_config"])["lr"] == pooled_lr


def test_policy_works_on_the_maze_grid():
    from ucap.models.il import PolicyConfig, PolicyNet

    net = PolicyNet(PolicyConfig(variant="union", grid=(19, 19), text_dim=8, channels=8))
    feats = net.features(torch.zeros(2, 19, 19, 3, dtype=torch.uint8) + 1, torch.zeros(2, 8), torch.tensor([0, 7]))
    assert net.logits(feats, "union").shape == (2, 19)


def test_torchrun_il_replicas_agree(data, tmp_path):
    import json
    import os
    import subprocess
    import sys

    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2", "-m", "ucap.cli",
           "train", "il", "--variant", "heads", "--data", str(data["pooled"]), "--out", str(out), "--encoder", "hash",
           "--steps", "4", "--batch-size", "32", "--channels", "8", "--precision", "fp32", "--ckpt-every", "2",
           "--val-every", "2", "--check-replicas", "--quiet"]
    result = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"},
                            timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    digests = sorted(out.glob("replica-*.sha256"))
    assert len(digests) == 2 and digests[0].read_text() == digests[1].read_text()
    assert json.loads((out / "config.json").read_text())["world_size"] == 2
