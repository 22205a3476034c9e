"""Models of partial-view agents (issue 54): an IVD on the agent's own pairs of views, IL policies with a frame
stack (the windows' history when training, FrameStack when acting, emptied at each episode's start), and
the refusals of what reads whole grids."""

import numpy as np
import pytest

from ucap.act.agent import load_agent
from ucap.act.methods import PolicyController
from ucap.core.embodiments import get_embodiment
from ucap.core.errors import UcapError
from ucap.data.generate import GenerationConfig, generate
from ucap.data.store import open_dataset
from ucap.data.windows import WindowLoader
from ucap.eval.evaluate import evaluate_agent
from ucap.models.il import FrameStack, Policy
from ucap.models.ivd import IVD
from ucap.train.il import ILTrainConfig, train_il
from ucap.train.ivd import IVDTrainConfig, train_ivd
from ucap.world.envs import make_env
from ucap.world.seeds import split_seeds

EGO = "ego_obs=left,right,forward,pickup,drop,toggle,done@egocentric"


@pytest.fixture(scope="module")
def ego(tmp_path_factory):
    root = tmp_path_factory.mktemp("ego")
    get_embodiment(EGO)
    return {"root": root, "train": generate(GenerationConfig("goto", "ego_obs", 60, block_size=30), root / "t.zarr",
                                            workers=1),
            "val": generate(GenerationConfig("goto", "ego_obs", 10, split="val", block_size=10), root / "v.zarr",
                            workers=1)}


def test_history_windows_pad_with_zeros_before_the_first_frame(ego):
    ds = open_dataset(ego["train"])
    batch = next(iter(WindowLoader(ds, batch_size=10_000, window=2, history=3, every_start=True, drop_last=False)))
    assert batch["frames"].shape[1:] == (5, 7, 7, 3) and batch["actions"].shape[1] == 4
    for k in range(0, len(batch["episode"]), 7):
        episode, t = ds.episode(int(batch["episode"][k])), int(batch["start"][k])
        for j in range(4):  # frames t-3 .. t: the episode's own, zeros before its start
            want = episode["frames"][t - 3 + j] if t - 3 + j >= 0 else np.zeros((7, 7, 3), np.uint8)
            assert np.array_equal(batch["frames"][k, j], want)
        assert batch["actions"][k, 3] == episode["actions"][t]  # step t is labelled after the stack
        assert (batch["actions"][k, :3][np.arange(3) + t - 3 < 0] == -1).all()
    plain = next(iter(WindowLoader(ds, batch_size=16, window=2, seed=4)))  # no history: as before
    assert plain["frames"].shape[1] == 2


def test_an_egocentric_ivd_trains_on_the_agents_own_views(ego, tmp_path):
    out = train_ivd(IVDTrainConfig(data=str(ego["train"]), val_data=str(ego["val"]), out=str(tmp_path / "ivd"),
                                   steps=60, batch_size=64, channels=16, precision="fp32", val_every=60,
                                   ckpt_every=60), "ego_obs", progress=False)
    ivd = IVD.load(out)
    assert ivd.net.config.observation == "egocentric"
    episode = open_dataset(ego["val"]).episode(0)
    frames, dirs = episode["frames"], episode["directions"]
    labels = ivd.predict(frames[:-1], frames[1:], np.stack([dirs[:-1], dirs[1:]], axis=1))
    assert labels.shape == episode["actions"].shape and set(labels.tolist()) <= set(get_embodiment("ego_obs").actions)
    assert ivd.metrics["val_accuracy"] > 0.6  # 3 navigation actions and done/pickup never seen: it learned
    with pytest.raises(UcapError, match="labels views with their directions"):
        ivd.predict(frames[:-1], frames[1:])


def test_frame_stacks_reset_at_each_episode_start():
    stack = FrameStack(3)
    view = lambda v: {"image": np.full((7, 7, 3), v, np.uint8)}  # noqa: E731
    stack.reset([view(1), view(1)])
    first = stack.push([view(1), view(2)], [0, 1])
    assert (first[:, :2] == 0).all() and first[0, 2, 0, 0, 0] == 1 and first[1, 2, 0, 0, 0] == 2
    stack.push([view(3), view(4)], [0, 1])
    stack.reset([view(5), view(5)], indices=[1])  # env 1 starts again: its stack only is emptied
    both = stack.push([view(6), view(7)], [0, 1])
    assert [int(v) for v in both[0, :, 0, 0, 0]] == [1, 3, 6] and [int(v) for v in both[1, :, 0, 0, 0]] == [0, 0, 7]


def test_an_egocentric_il_policy_trains_and_acts_in_the_harness(ego, tmp_path):
    config = dict(data=str(ego["train"]), val_data=str(ego["val"]), encoder="hash", steps=30, batch_size=64,
                  channels=16, precision="fp32", val_every=30, ckpt_every=30, variant="sa")
    with pytest.raises(UcapError, match="the grounding stage finds the goal cell of the whole grid"):
        train_il(ILTrainConfig(out=str(tmp_path / "g"), **config), progress=False)  # --goal-loss 0.1 by default
    out = train_il(ILTrainConfig(out=str(tmp_path / "il"), goal_loss=0.0, **config), progress=False)
    policy = Policy.load(out)
    assert (policy.net.config.observation, policy.net.config.history) == ("egocentric", 4)
    controller = PolicyController(policy)
    result = evaluate_agent("goto", "ego_obs", controller, split_seeds("goto", "val", 3), budget=18)
    assert result["episodes"] == 3 and 0 <= result["success_rate"] <= 1
    assert (controller.stack.frames.shape[1:]) == (4, 7, 7, 3)
    agent = load_agent(policy=str(out), embodiment="ego_obs")  # a user's own loop, its observations checked
    env = make_env("goto", "ego_obs")
    obs, _ = env.reset(seed=split_seeds("goto", "val", 1)[0])
    assert int(agent.act(obs)) in get_embodiment("ego_obs").actions
    with pytest.raises(UcapError, match=r"obs\['image'\] is \(8, 8, 3\), but the egocentric view is \(7, 7, 3\)"):
        agent.act({**obs, "image": np.zeros((8, 8, 3), np.uint8)})
    with pytest.raises(UcapError, match="this policy acts on egocentric observations; agent 'standard' sees full"):
        policy.act(np.zeros((1, 8, 8, 3), np.uint8), ["go to the red ball"], "standard")


def test_whole_grid_models_refuse_partial_views_in_one_line(ego, tmp_path):
    from ucap.act.methods import PlanningController, PlanSource  # noqa: F401  (the planner's controller)
    from ucap.train.planner import TrainConfig, train_planner

    with pytest.raises(UcapError, match="the planner reads whole grids; this data is egocentric"):
        train_planner(TrainConfig(data=str(ego["train"]), out=str(tmp_path / "p"), steps=1, encoder="hash",
                                  precision="fp32"), progress=False)
    env = make_env("goto", "ego_obs")
    with pytest.raises(UcapError, match="the planner plans whole grids; agent 'ego_obs' sees egocentric"):
        controller = PlanningController.__new__(PlanningController)
        controller.begin([env], [env.reset(seed=0)[0]])
