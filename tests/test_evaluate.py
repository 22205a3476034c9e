"""IVDs, plan diagnostics, the UCAP/oracle controllers and the evaluation harness."""

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from ucap.act import snap
from ucap.act.methods import (
    DONE,
    INFERENCE_PRESETS,
    Controller,
    ExpertController,
    InferenceConfig,
    PlanningController,
    PlanSource,
    PolicyController,
    build_method,
    oracle_frames,
    planner_frames,
)
from ucap.core.embodiments import PAPER_AGENTS, get_embodiment
from ucap.core.errors import UcapError
from ucap.data import GenerationConfig, generate, write_mix
from ucap.eval.evaluate import evaluate
from ucap.models.dynamics import TRUE_DYNAMICS as TRUE
from ucap.models.ivd import IVD, load_ivds
from ucap.models.planner.model import HORIZON
from ucap.train.ivd import IVDTrainConfig, train_ivd, train_ivds
from ucap.world import frames
from ucap.world.envs import make_env
from ucap.world.expert import expert_plan
from ucap.world.seeds import layout_hash, split_of, split_seeds

torch.set_num_threads(1)
REFERENCE = INFERENCE_PRESETS["reference"]  # rounded plans, every planned action run


# --- frame dynamics and diagnostics ------------------------------------------------------

@pytest.mark.parametrize("level", ["goto-distractor", "goto-distractor-large"])
def test_frame_dynamics_match_the_environment(level, paper_agent):
    rng = np.random.default_rng(paper_agent)
    env = make_env(level, paper_agent)
    emb = env.embodiment
    checked = 0
    for seed in range(8 if level == "goto-distractor" else 5):
        obs, _ = env.reset(seed=seed)
        plan = expert_plan(env) or []
        env.reset(seed=seed)
        for t in range(40):
            # follow the expert part of the way (through doors in the maze), else act at random
            action = plan[t] if t < len(plan) - 1 else int(rng.choice(emb.actions))
            before = obs["image"]
            predicted = frames.step_frame(before, action)
            obs, _, terminated, _, _ = env.step(action)
            if predicted is not None:
                assert frames.same_ignoring_hidden(predicted, obs["image"]), (seed, t, action)
                assert snap.feasible(before, obs["image"], emb, TRUE) or action in (3, 4)
                checked += 1
            if terminated:
                break
    assert checked > 40


def _real_transition(agent="standard"):
    env = make_env("goto-distractor", agent)
    obs, _ = env.reset(seed=4)
    action = expert_plan(env)[0]
    after = env.step(action)[0]["image"]
    return obs["image"], after, get_embodiment(agent)


def test_diagnostics_on_hand_made_plans():
    before, after, standard = _real_transition()
    assert frames.is_valid(after) and frames.static_layout_kept(after, before) and snap.feasible(before, after,
                                                                                                   standard, TRUE)
    # Infeasible: the agent jumps two cells (valid grid, layout kept, but no single action does it).
    (x, y), = frames.agent_cells(before)
    jump = before.copy()
    free = [(i, j) for i in range(8) for j in range(8)
            if before[i, j, 0] == 1 and abs(i - x) + abs(j - y) >= 3]
    jump[x, y] = (1, 0, 0)
    jump[free[0]] = (10, 0, before[x, y, 2])
    assert frames.is_valid(jump) and frames.static_layout_kept(jump, before)
    assert not snap.feasible(before, jump, standard, TRUE)
    # Sideways: feasible for dir8 (right_move_no_turn), not for the standard agent.
    d = int(before[x, y, 2])
    rx, ry = [(1, 0), (0, 1), (-1, 0), (0, -1)][(d + 1) % 4]
    if before[x + rx, y + ry, 0] == 1:
        side = before.copy()
        side[x, y], side[x + rx, y + ry] = (1, 0, 0), (10, 0, d)
        assert snap.feasible(before, side, get_embodiment("dir8"), TRUE)
        assert not snap.feasible(before, side, standard, TRUE)
    # Invalid: two agents, or an unknown object code; a moved object breaks the static layout.
    two = after.copy()
    two[free[1]] = (10, 0, 1)
    assert not frames.is_valid(two) and not snap.feasible(before, two, standard, TRUE)
    bad = after.copy()
    bad[free[1]] = (13, 0, 0)
    assert not frames.is_valid(bad)
    moved = after.copy()
    obj = np.argwhere(np.isin(after[..., 0], (5, 6, 7)))[0]
    moved[tuple(free[2])], moved[tuple(obj)] = after[tuple(obj)], (1, 0, 0)
    assert frames.is_valid(moved) and not frames.static_layout_kept(moved, before)


def test_projection_gives_a_valid_grid_with_the_current_layout():
    before, after, _ = _real_transition()
    noisy = after.copy()
    noisy[0, 0] = (3, 4, 1)  # garbage on a wall cell
    projected = snap.project(noisy, before, TRUE)
    assert frames.is_valid(projected) and frames.static_layout_kept(projected, before)
    assert np.array_equal(projected, after)


def _expert_frames(agent):
    """(embodiment, the grid of a fixed layout, the expert's next 3 frames from it)."""
    env = make_env("goto-distractor", agent)
    obs, _ = env.reset(seed=11)
    return get_embodiment(agent), obs["image"], np.stack([env.step(a)[0]["image"] for a in expert_plan(env)[:3]])


@pytest.mark.parametrize("agent", PAPER_AGENTS)
def test_feasible_projection_keeps_expert_plans_and_makes_any_plan_one_action_per_step(agent):
    emb, current, truth = _expert_frames(agent)
    np.testing.assert_array_equal(snap.project_feasible(truth, current, emb, TRUE), truth)  # feasible plans unchanged
    # A plan that teleports the agent: each projected frame is one legal action from the previous one,
    # the one nearest the planned pose among those that change the state.
    (x, y), = frames.agent_cells(current)
    free = [(i, j) for i in range(8) for j in range(8) if current[i, j, 0] == 1 and abs(i - x) + abs(j - y) >= 4]
    far = current.copy()
    far[x, y], far[free[0]] = (1, 0, 0), (10, 0, 0)
    projected = snap.project_feasible(np.stack([far] * 3), current, emb, TRUE)
    chain = [current, *projected]
    for before, after in zip(chain, chain[1:]):
        assert snap.feasible(before, after, emb, TRUE) and frames.static_layout_kept(after, current)
    for before, after in zip(chain, chain[1:]):
        moves = [n for a in emb.actions if (n := frames.step_frame(before, a)) is not None
                 and not np.array_equal(n, before) and frames.static_layout_kept(n, before)]
        assert not np.array_equal(after, before)
        assert snap._pose_distance(after, far) == min(snap._pose_distance(n, far) for n in moves)
    # Invalid planned frames (two agents) are projected onto valid grids first.
    two = far.copy()
    two[free[1]] = (10, 0, 1)
    assert snap.feasible(current, snap.project_feasible(two[None], current, emb, TRUE)[0], emb, TRUE)


@pytest.mark.parametrize("agent", PAPER_AGENTS)
def test_reach_snap_ends_where_the_plan_ends_by_the_agents_own_legal_moves(agent):
    emb, current, truth = _expert_frames(agent)
    reached = snap.reach_plan(truth, current, emb, TRUE)
    assert reached.shape == truth.shape and frames.pose_of(reached[-1]) == frames.pose_of(truth[-1])
    chain = [current, *reached]
    for before, after in zip(chain, chain[1:]):  # legal one action at a time (a short chain is padded)
        assert snap.feasible(before, after, emb, TRUE) or np.array_equal(before, after)
    # A plan that stays put falls back to the one-step snapping, which never stands still.
    still = np.stack([current] * 3)
    np.testing.assert_array_equal(snap.reach_plan(still, current, emb, TRUE),
                                  snap.project_feasible(still, current, emb, TRUE))


def test_reach_snap_gets_a_new_motion_where_a_forward_plan_goes():
    """left_right has no forward move: a plan one cell ahead becomes turn right, step left."""
    emb = get_embodiment("left_right")
    env = make_env("goto-distractor", emb)
    for seed in range(20):
        obs, _ = env.reset(seed=seed)
        current = obs["image"]
        ahead = frames.step_frame(current, get_embodiment("standard").actions[2])  # the standard agent's forward
        if frames.pose_of(ahead)[:2] != frames.pose_of(current)[:2]:
            break
    reached = snap.reach_plan(np.stack([ahead] * 3), current, emb, TRUE)
    x, y, heading = frames.pose_of(current)
    assert frames.pose_of(reached[0]) == (x, y, (heading + 1) % 4)  # turn right,
    assert frames.pose_of(reached[1])[:2] == frames.pose_of(ahead)[:2]  # step left: there after two actions


def test_feasible_snap_and_execute_one_action_per_plan():
    calls = {"n": 0}
    oracle = oracle_frames()

    def counting(envs, obs, indices):
        calls["n"] += len(indices)
        return oracle.frames(envs, obs, indices)

    class Replay:  # an "IVD" that labels with the true action, found by the frame dynamics
        def __init__(self, emb):
            self.emb = emb

        def predict(self, before, after):
            return np.array([next(a for a in self.emb.actions if (n := frames.step_frame(b, a)) is not None
                                  and frames.same_ignoring_hidden(n, c)) for b, c in zip(before, after)])

    source = PlanSource(oracle.horizon, counting)
    ivds = {0: Replay(get_embodiment("standard"))}
    report = evaluate("goto-distractor", ["standard"],
                      lambda: PlanningController("oracle", source, ivds, InferenceConfig(snap="feasible", execute=1),
                                                 TRUE),
                      "oracle", episodes=8)
    r = report["results"]["standard"]
    assert r["success_rate"] == 1.0 and r["plan_diagnostics"]["feasible_rate"] == 1.0
    steps = r["mean_steps_to_success"] * 8
    assert calls["n"] == steps  # one plan per executed action
    with pytest.raises(UcapError, match="execute must be <= 3"):  # InferenceConfig checks its bounds
        PlanningController("x", source, ivds, InferenceConfig(execute=4), TRUE)
    with pytest.raises(UcapError, match="unknown snap"):
        InferenceConfig(snap="nearest")


class _FakePlanner:
    """A planner of horizon 2 that imagines the current grid standing still."""

    class config:
        horizon, goal_head = 2, False

    def plan(self, frames, missions, agents, sampler, nfe, seed):
        return np.repeat(np.asarray(frames)[:, None], self.config.horizon, axis=1)


class _Done:  # an "IVD" that always answers done
    def predict(self, before, after):
        return np.full(len(before), DONE)


def test_the_plan_horizon_is_the_planners():
    assert oracle_frames().horizon == HORIZON
    controller = PlanningController("ucap", planner_frames(_FakePlanner()), {0: _Done()}, REFERENCE)
    envs = [make_env("goto-distractor", "standard") for _ in range(3)]
    obs = [env.reset(seed=s)[0] for env, s in zip(envs, range(3))]
    controller.begin(envs, obs)
    active = np.ones(3, dtype=bool)
    for _ in range(4):  # two plans per env: each of 2 frames, both actions run
        assert (controller.act(envs, obs, active) == DONE).all()
    assert [[p.shape[0] for p in log] for log in controller.plans_log] == [[2, 2]] * 3
    assert controller.diagnostics.planned == 3 * 2 * 2
    with pytest.raises(UcapError, match="horizon"):
        PlanningController("ucap", planner_frames(_FakePlanner()), {}, InferenceConfig(execute=3), TRUE)


def test_every_controller_satisfies_the_protocol():
    class StubPolicy:
        def act(self, frames, missions, agent):
            return np.zeros(len(frames), dtype=int)

    controllers = [ExpertController(), PolicyController(StubPolicy()),
                   PlanningController("oracle-planner", oracle_frames(), {}, dynamics=TRUE),
                   PlanningController("ucap", planner_frames(_FakePlanner()), {}, dynamics=TRUE)]
    for controller in controllers:
        assert isinstance(controller, Controller), type(controller).__name__
        assert isinstance(controller.name, str)
    assert [c.diagnostics is None for c in controllers] == [True, True, False, False]
    assert isinstance(build_method("goto", expert=True).make(), Controller)


# --- IVDs -----------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def ivd_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("ivd")
    paths = [generate(GenerationConfig("goto-distractor", get_embodiment(a).name, 160, block_size=80),
                      root / f"{a}.zarr", workers=1) for a in PAPER_AGENTS]
    pooled = write_mix(paths, root / "pooled.zarr")
    config = IVDTrainConfig(data=str(pooled), out=str(root / "ivds"), steps=120, batch_size=64, channels=32,
                            lr=1e-2, val_every=120, ckpt_every=120, log_every=40, precision="fp32")
    runs = train_ivds(config, progress=False)
    return {"root": root, "pooled": pooled, "runs": runs, "ivds": root / "ivds"}


def test_ivds_learn_the_dynamics_of_every_agent(ivd_data):
    assert set(ivd_data["runs"]) == {get_embodiment(a).name for a in PAPER_AGENTS}
    ivds = load_ivds(ivd_data["ivds"])
    assert set(ivds) == set(PAPER_AGENTS)
    for agent_id, ivd in ivds.items():
        assert ivd.metrics["val_accuracy"] >= 0.95, (get_embodiment(agent_id).name, ivd.metrics)
        # Predictions are global ids within the agent's action space.
        env = make_env("goto-distractor", agent_id)
        obs, _ = env.reset(seed=11)
        after = env.step(expert_plan(env)[0])[0]["image"]
        assert ivd.predict(obs["image"][None], after[None])[0] in ivd.embodiment.action_set


def test_oracle_planner_with_ivds_nearly_always_succeeds(ivd_data):
    ivds = load_ivds(ivd_data["ivds"])
    report = evaluate("goto-distractor", PAPER_AGENTS,
                      lambda: PlanningController("oracle-planner", oracle_frames(), ivds, REFERENCE, TRUE),
                      "oracle-planner", episodes=24)
    for name, r in report["results"].items():
        assert r["success_rate"] >= 0.9, (name, r)
        assert r["plan_diagnostics"]["valid_rate"] == 1.0 and r["plan_diagnostics"]["static_rate"] == 1.0
        assert r["plan_diagnostics"]["feasible_rate"] > 0.9


def test_a_universal_ivd_labels_agents_it_never_saw(ivd_data, tmp_path):
    """Trained on agents 0-5 only, masked to each agent's actions, it labels agents 6 and 7 zero-shot."""
    from ucap.core.embodiments import IN_DISTRIBUTION, OUT_OF_DISTRIBUTION
    from ucap.data import open_dataset
    from ucap.models.ivd import AnyAgentIVDs, accuracy

    seen = write_mix([ivd_data["root"] / f"{a}.zarr" for a in IN_DISTRIBUTION], tmp_path / "seen.zarr")
    config = IVDTrainConfig(data=str(seen), out=str(tmp_path / "universal"), agent="universal", steps=300,
                            batch_size=64, channels=32, lr=1e-2, val_every=300, ckpt_every=300, precision="fp32")
    runs = train_ivds(config, progress=False)
    ivds = load_ivds(runs["universal"])
    assert isinstance(ivds, AnyAgentIVDs)
    for agent_id in OUT_OF_DISTRIBUTION:
        ds = open_dataset(ivd_data["root"] / f"{agent_id}.zarr")
        acc, _ = accuracy(ivds[agent_id].net, ds, np.arange(ds.num_episodes))
        assert acc >= 0.9, (get_embodiment(agent_id).name, acc)
        env = make_env("goto-distractor", agent_id)  # predictions stay within the agent's own actions
        obs, _ = env.reset(seed=3)
        frames = [obs["image"]]
        for action in expert_plan(env)[:4]:
            frames.append(env.step(action)[0]["image"])
        labels = ivds[agent_id].predict(np.stack(frames[:-1]), np.stack(frames[1:]))
        assert set(labels.tolist()) <= get_embodiment(agent_id).action_set
    method = build_method("goto-distractor", oracle_planner=True, ivd=[runs["universal"], ivd_data["ivds"]],
                          inference=InferenceConfig(dynamics="true"))
    assert method.make().ivds[0].net.config.agent == "standard"  # an agent's own IVD is used before the universal
    with pytest.raises(UcapError, match="only a universal IVD"):
        load_ivds(ivd_data["ivds"])[0].for_agent("wsad")


def test_training_every_agents_ivd_opens_the_pooled_data_once(ivd_data, tmp_path, monkeypatch):
    from ucap.data import store
    from ucap.train import loop

    opened = []
    monkeypatch.setattr(store, "open_dataset", lambda path, real=store.open_dataset: opened.append(path) or real(path))
    config = IVDTrainConfig(data=str(ivd_data["pooled"]), out=str(tmp_path / "ivds"), steps=1, batch_size=8,
                            channels=8, val_every=1, ckpt_every=1, warmup=0, precision="fp32")
    assert len(train_ivds(config, progress=False)) == len(PAPER_AGENTS)
    assert opened == [str(ivd_data["pooled"])] and loop._OPENED is None  # 8 runs, one opening; none kept after


def test_ivd_resume_and_errors(ivd_data, tmp_path):
    config = IVDTrainConfig(data=str(ivd_data["pooled"]), out=str(tmp_path / "one"), steps=6, batch_size=32,
                            channels=8, val_every=3, ckpt_every=3, precision="fp32")
    full = train_ivd(IVDTrainConfig(**{**config.to_dict(), "out": str(tmp_path / "full")}), "wsad", progress=False)
    train_ivd(config, "wsad", progress=False, stop_at=3)
    resumed = train_ivd(config, "wsad", resume=True, progress=False)
    a = torch.load(full / "last.pt", weights_only=True)["model"]
    b = torch.load(resumed / "last.pt", weights_only=True)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(UcapError, match="--resume"):
        train_ivd(config, "wsad", progress=False)
    with pytest.raises(UcapError, match="no episodes of agent"):
        train_ivd(IVDTrainConfig(**{**config.to_dict(), "out": str(tmp_path / "x")}), "all", progress=False)
    with pytest.raises(UcapError, match="no IVD"):
        load_ivds(tmp_path / "nothing")
    with pytest.raises(UcapError, match="ucap-ivd"):
        IVD.load(_planner_like(tmp_path))


def test_ivd_training_shards_the_agents_episodes_by_rank(ivd_data, tmp_path, monkeypatch):
    """Under torchrun (RANK, WORLD_SIZE) each rank trains on its own shard of the agent's training episodes."""
    from ucap.data import open_dataset

    runs = []
    import ucap.train.ivd

    monkeypatch.setattr(ucap.train.ivd, "fit", lambda run, config, **kw: runs.append(run))  # no process group needed
    monkeypatch.setenv("WORLD_SIZE", "2")
    for rank in (0, 1):
        monkeypatch.setenv("RANK", str(rank))
        train_ivd(IVDTrainConfig(data=str(ivd_data["pooled"]), out=str(tmp_path / f"r{rank}"), batch_size=64),
                  "wsad", progress=False)
    mine = np.flatnonzero(open_dataset(ivd_data["pooled"]).agents == get_embodiment("wsad").id)
    training = np.setdiff1d(mine, mine[::20])  # every 20th is held out for validation
    for rank, run in enumerate(runs):
        batches = run.batches(0)
        seen = {int(e) for _ in range(100) for e in next(batches)["episode"]}  # several epochs
        assert seen == set(training[rank::2].tolist()), rank


def _planner_like(tmp_path):
    path = tmp_path / "p.pt"
    torch.save({"format": "ucap-planner", "version": 1}, path)
    return path


# --- the harness --------------------------------------------------------------------------------

def test_expert_succeeds_on_the_test_layouts_and_results_repeat():
    a = evaluate("goto-distractor", [0, 4, 6], ExpertController, "expert", episodes=40)
    b = evaluate("goto-distractor", [0, 4, 6], ExpertController, "expert", episodes=40)
    assert a["results"] == b["results"]
    assert all(r["success_rate"] == 1.0 and r["stderr"] == 0.0 for r in a["results"].values())
    # The test layouts are test-split layouts, the same for every agent and method.
    env = make_env("goto-distractor")
    for s in split_seeds("goto-distractor", "test", 40):
        obs, _ = env.reset(seed=s)
        assert split_of(layout_hash(obs["image"], obs["mission"])) == "test"


class _Recorder(ExpertController):
    """The expert, remembering which envs it was asked to act for at each step."""

    def begin(self, envs, obs):
        super().begin(envs, obs)
        self.envs, self.asked = envs, []

    def act(self, envs, obs, active):
        self.asked.append(active.copy())
        return super().act(envs, obs, active)


def test_finished_environments_stop_stepping():
    recorder = _Recorder()
    report = evaluate("goto-distractor", ["standard"], lambda: recorder, "expert", episodes=16, budget=18)
    steps = np.array([env.step_count for env in recorder.envs])
    lengths = np.array([len(expert_plan_at(s)) for s in split_seeds("goto-distractor", "test", 16)])
    assert np.array_equal(steps, np.maximum(lengths, 1))  # no env stepped after it succeeded
    assert report["results"]["standard"]["mean_steps_to_success"] == pytest.approx(steps.mean())
    # Envs that finished were reported inactive from then on.
    asked = np.array(recorder.asked)
    for i, n in enumerate(steps):
        assert asked[:n, i].all() and not asked[n:, i].any()


def expert_plan_at(seed):
    env = make_env("goto-distractor", "standard")
    env.reset(seed=seed)
    return expert_plan(env)


def test_budget_limits_steps():
    report = evaluate("goto-distractor-large", ["left_right"], ExpertController, "expert", episodes=8, budget=5)
    assert report["config"]["budget"] == 5
    assert report["results"]["left_right"]["success_rate"] < 1.0


def test_ucap_path_runs_for_an_unseen_agent(ivd_data, tmp_path):
    from ucap.act.planner import Planner
    from ucap.core.runtime import resolve_device
    from ucap.eval.render import sample_figure
    from ucap.train.planner import TrainConfig, train_planner

    out = train_planner(TrainConfig(data=str(ivd_data["root"] / "0.zarr"), out=str(tmp_path / "p"), preset="tiny",
                                    steps=2, batch_size=8, encoder="hash", precision="fp32", ckpt_every=2),
                        progress=False)
    planner = Planner.load(out)
    ivds = load_ivds(ivd_data["ivds"])
    inference = InferenceConfig(sampler="euler", nfe=2, snap="project", execute=None)
    report = evaluate("goto-distractor", ["all_diagonal"],
                      lambda: PlanningController("ucap", planner_frames(planner, inference), ivds, inference, TRUE),
                      "ucap", episodes=6, budget=6)
    r = report["results"]["all_diagonal"]
    assert r["episodes"] == 6 and 0.0 <= r["success_rate"] <= 1.0
    assert r["plan_diagnostics"]["planned_transitions"] >= 6 * 3
    assert r["plan_diagnostics"]["valid_rate"] == 1.0  # projection always gives valid grids
    with pytest.raises(UcapError, match="no IVD"):
        evaluate("goto-distractor", ["all_diagonal"],
                 lambda: PlanningController("ucap", planner_frames(planner), {}, dynamics=TRUE), "ucap", episodes=2)
    # The factory: the planner on the inference device, the inference settings in the report's config.
    method = build_method("goto-distractor", planner=out, ivd=ivd_data["ivds"], inference=inference)
    assert method.name == "ucap" and method.config["inference"] == inference.to_dict()
    assert method.config["device"] == str(resolve_device("auto"))
    assert isinstance(method.make(), Controller) and method.make().horizon == planner.config.horizon
    with pytest.raises(UcapError, match="trained on"):
        build_method("goto", planner=out, ivd=ivd_data["ivds"])
    # `ucap sample`'s figure: the start and the plan over the start and the expert's next frames.
    image, mission = sample_figure(planner, "goto-distractor", "standard", 0, inference)
    tile, gap, frames = 16, 6, 1 + planner.config.horizon
    assert image.shape == (2 * 8 * tile + gap, frames * 8 * tile + (frames - 1) * gap, 3) and mission


def test_every_network_of_a_method_runs_on_the_inference_device(ivd_data, monkeypatch):
    """IVDs and IL policies follow --device like the planner (a fake device: there is no GPU here)."""
    from types import SimpleNamespace

    from ucap.act import methods
    from ucap.models.il import Policy

    placed = []
    monkeypatch.setattr(methods, "resolve_device", lambda name: f"<{name}>")
    monkeypatch.setattr(IVD, "to", lambda self, device: placed.append(device) or self)
    method = build_method("goto-distractor", oracle_planner=True, ivd=ivd_data["ivds"],
                          inference=InferenceConfig(device="cuda:1", dynamics="true"))
    assert placed == ["<cuda:1>"] * len(PAPER_AGENTS) and method.config["device"] == "<cuda:1>"

    class Loaded:  # what Policy.load gives
        net = SimpleNamespace(config=SimpleNamespace(variant="union"))
        level = "goto"

        def to(self, device):
            placed.append(device)
            return self

    monkeypatch.setattr(Policy, "load", lambda path: Loaded())
    placed.clear()
    method = build_method("goto", policy="run", inference=InferenceConfig(device="cuda"))
    assert placed == ["<cuda>"] and method.config["device"] == "<cuda>"


def test_a_missing_gpu_is_one_clear_error(ivd_data, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(UcapError, match="--device cuda was requested but no CUDA GPU is available"):
        build_method("goto-distractor", oracle_planner=True, ivd=ivd_data["ivds"],
                     inference=InferenceConfig(device="cuda"))
    with pytest.raises(UcapError, match="unknown device 'gpu'"):
        build_method("goto-distractor", oracle_planner=True, ivd=ivd_data["ivds"],
                     inference=InferenceConfig(device="gpu"))
    assert build_method("goto", expert=True, inference=InferenceConfig(device="cuda")).name == "expert"  # no network
    ivd = load_ivds(ivd_data["ivds"])[get_embodiment("wsad").id].to("cpu")  # on the CPU: numpy in, numpy out
    env = make_env("goto-distractor", "wsad")
    obs, _ = env.reset(seed=11)
    after = env.step(expert_plan(env)[0])[0]["image"]
    assert isinstance(ivd.predict(obs["image"][None], after[None]), np.ndarray)


def test_evaluate_cli_expert_json(tmp_path):
    out = tmp_path / "report.json"
    result = subprocess.run([sys.executable, "-m", "ucap.cli", "evaluate", "--level", "goto", "--agent", "wsad,dir8",
                             "--episodes", "20", "--expert", "--json", "--quiet", "--out", str(out)],
                            capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    written = json.loads(out.read_text())  # the file is marked and sealed (format, sealed, sha256): --json prints
    assert written.pop("format") == "ucap-evaluation-report" and written.pop("sealed") and written.pop("sha256")
    assert report == written  # the very report --out writes
    assert report["level"] == "goto" and report["method"] == "expert"
    assert set(report["results"]) == {"wsad", "dir8"}
    assert report["results"]["wsad"]["episodes"] == 20 and report["results"]["wsad"]["success_rate"] == 1.0
    bad = subprocess.run([sys.executable, "-m", "ucap.cli", "evaluate", "--level", "goto", "--oracle-planner"],
                         capture_output=True, text=True)
    assert bad.returncode == 1 and bad.stderr.strip().startswith("ucap: error:") and "--ivd" in bad.stderr


def test_render_draws_an_episode_with_its_plans(ivd_data, tmp_path):
    from PIL import Image

    from ucap.eval.render import render_episode, save_gif

    ivds = load_ivds(ivd_data["ivds"])
    images, success = render_episode("goto-distractor", get_embodiment("wsad"), 5,
                                     PlanningController("oracle-planner", oracle_frames(), ivds, REFERENCE))
    assert success and len(images) >= 2
    path = save_gif(images, tmp_path / "episode.gif")
    gif = Image.open(path)
    assert gif.n_frames == len(images) and gif.size == (images[0].shape[1], images[0].shape[0])
    # The plan shown beside the first real frame is the oracle's true next frame, not the blanks the last
    # image (the outcome, no plan) shows there; the caption band (16 rows) is left out.
    plans = [image[16:, image.shape[1] // 4:] for image in (images[0], images[-1])]
    assert plans[0].any() and not np.array_equal(plans[0], plans[1])


def test_val_and_test_evaluations_use_disjoint_layouts_of_their_own_split():
    from ucap.world.envs import get_level

    spec = get_level("goto-distractor")
    starts = {}
    for split in ("val", "test"):
        report = evaluate(spec, ["standard"], ExpertController, "expert", episodes=6, split=split)
        assert report["config"]["split"] == split and report["results"]["standard"]["success_rate"] == 1.0
        env = make_env(spec)
        starts[split] = set()
        for seed in split_seeds(spec, split, 6):
            obs, _ = env.reset(seed=seed)
            start = layout_hash(obs["image"], obs["mission"])
            starts[split].add(start)
            assert split_of(start) == split
    assert not starts["val"] & starts["test"]
    with pytest.raises(UcapError, match="evaluation split"):
        evaluate(spec, ["standard"], ExpertController, "expert", episodes=2, split="train")
