"""Imitation-learning baselines: every variant learns, routes agents to their own actions, evaluates."""

import numpy as np
import pytest
import torch

from ucap.baselines import ILTrainConfig, Policy, PolicyController, train_il
from ucap.data import GenerationConfig, generate, write_mix
from ucap.embodiments import get_embodiment
from ucap.errors import UcapError
from ucap.data import open_dataset
from ucap.evaluate import evaluate_agent
from ucap.training import load_checkpoint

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
                lr=3e-3, val_every=300, ckpt_every=300, precision="fp32")
    base.update(kw)
    return ILTrainConfig(**base)


@pytest.fixture(scope="module")
def trained(data, tmp_path_factory):
    root = tmp_path_factory.mktemp("il-runs")
    return {v: train_il(_config(data, root / v, variant=v), progress=False) for v in ("union", "heads")} | {
        "sa": train_il(_config(data, root / "sa", variant="sa", data=str(data["paths"]["wsad"])), progress=False)}


class _Random:
    def __init__(self, seed=0):
        self.rng = np.random.default_rng(seed)

    def begin(self, envs, obs):
        self.actions = envs[0].unwrapped.embodiment.actions

    def act(self, envs, obs, active):
        return self.rng.choice(self.actions, size=len(envs))


@pytest.mark.parametrize("variant", ["union", "heads", "sa"])
def test_every_variant_beats_a_random_policy_on_its_training_layouts(trained, data, variant):
    policy = Policy.load(trained[variant])
    for name in (["wsad"] if variant == "sa" else AGENTS):
        seeds = open_dataset(data["paths"][name]).seeds[:64].tolist()
        learned = evaluate_agent("goto-distractor", name, PolicyController(policy), seeds, budget=18)
        random = evaluate_agent("goto-distractor", name, _Random(), seeds, budget=18)
        assert learned["success_rate"] > random["success_rate"] + 0.2, (name, learned, random)


@pytest.mark.parametrize("variant", ["union", "heads"])
def test_each_agent_gets_only_its_own_actions(trained, data, variant):
    policy = Policy.load(trained[variant])
    from ucap.envs import make_env
    for name in AGENTS:
        env = make_env("goto-distractor", name)
        frames, missions = [], []
        for seed in range(20):
            obs, _ = env.reset(seed=seed)
            frames.append(obs["image"])
            missions.append(obs["mission"])
        actions = policy.act(np.stack(frames), missions, name)
        assert set(actions.tolist()) <= get_embodiment(name).action_set


def test_heads_policy_refuses_an_agent_without_a_head(trained):
    policy = Policy.load(trained["heads"])
    with pytest.raises(UcapError, match="no head"):
        policy.act(np.zeros((1, 8, 8, 3), np.uint8), ["go to the red ball"], "left_right")
    # The union policy accepts any agent (masked to its legal actions).
    union = Policy.load(trained["union"])
    assert union.act(np.zeros((1, 8, 8, 3), np.uint8) + 1, ["go to the red ball"], "left_right")[0] in \
        get_embodiment("left_right").action_set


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
