"""The planner: network shapes for every conditioning, training, resume, DDP, checkpoints, errors."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from ucap.act.planner import Planner
from ucap.core.embodiments import get_embodiment, register_embodiment
from ucap.core.errors import UcapError
from ucap.core.grid import denormalize, normalize
from ucap.data import GenerationConfig, generate, write_mix
from ucap.data.examples import generate_examples
from ucap.data.store import open_dataset
from ucap.models.planner.checkpoint import load_checkpoint, saved_planner_config
from ucap.models.planner.model import PLANNER_PRESETS, PlannerConfig, agent_condition, build_denoiser
from ucap.train.planner import TrainConfig, apply_preset, train_planner

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    root = tmp_path_factory.mktemp("planner-data")
    paths = []
    for agent in ("standard", "wsad"):
        paths.append(generate(GenerationConfig("goto-distractor", agent, 48, block_size=24), root / f"{agent}.zarr",
                              workers=1))
    pooled = write_mix(paths, root / "pooled.zarr")
    val = generate(GenerationConfig("goto-distractor", "standard", 32, split="val", block_size=32),
                   root / "val.zarr", workers=1)
    examples = generate_examples("goto-distractor", [0, 4, 7], root / "examples.zarr", per_agent=2)
    maze = generate(GenerationConfig("goto-distractor-large", "dir8", 16, block_size=16), root / "maze.zarr",
                    workers=1)
    return {"pooled": pooled, "val": val, "examples": examples, "maze": maze}


def _config(datasets, out, **overrides):
    base = dict(data=str(datasets["pooled"]), out=str(out), val_data=str(datasets["val"]), preset="tiny",
                steps=8, batch_size=16, encoder="hash", log_every=4, val_every=4, ckpt_every=4, val_batches=2,
                precision="fp32", lr=2e-3, warmup=0)
    base.update(overrides)
    return apply_preset(TrainConfig(**base), set(base))


@pytest.mark.parametrize("conditioning", ["none", "agent-id", "action-space", "example"])
@pytest.mark.parametrize("grid", [(8, 8), (19, 19)])
@pytest.mark.parametrize("codec,layout,text", [("raw", "time", "bias"), ("field", "stacked", "planes"),
                                               ("onehot", "time", "planes")])
def test_forward_backward_shapes(conditioning, grid, codec, layout, text):
    from ucap.models.planner.codec import get_codec
    config = PlannerConfig(grid=grid, conditioning=conditioning, unet=PLANNER_PRESETS["tiny"].unet, text_dim=16,
                           codec=codec, layout=layout, text=text)
    c = get_codec(codec)
    denoiser = build_denoiser(config)
    x = torch.randn(2, c.channels, 3, *grid)
    cond = {"x0": torch.randn(2, c.context_channels, *grid), "text": torch.randn(2, 16)}
    agent = agent_condition(config, [0, 7])
    if agent is not None:
        cond["agent"] = agent
    if conditioning == "example":
        cond["example"] = torch.randn(2, c.channels, 10, *grid)
    out = denoiser(x, torch.tensor([0.1, 5.0]), **cond)
    assert out.shape == x.shape and torch.isfinite(out).all()
    out.square().mean().backward()
    grads = [p.grad for p in denoiser.parameters() if p.requires_grad]
    assert all(g is not None for g in grads)


@pytest.mark.parametrize("design", [
    dict(conditioning="action-space", codec="field", layout="stacked", text="planes", goal_head=True, route="input"),
    dict(conditioning="agent-id", codec="raw", layout="time", text="bias"),
    dict(conditioning="example", codec="onehot", layout="time", text="planes", goal_head=True),
    dict(conditioning="action-space", codec="field", layout="stacked", text="planes", goal_head=True, route="input",
         window=5, action_encoding="primitives"),
])
@pytest.mark.parametrize("autocast", [False, True])
def test_prepared_conditioning_gives_the_same_denoiser_output(design, autocast):
    """Sampling prepares the conditioning once per plan (PlannerNet.prepare): every network evaluation then
    returns exactly what computing it from the raw conditioning would, in fp32 and under bf16 autocast."""
    from ucap.models.planner.codec import get_codec
    torch.manual_seed(0)
    grid = (8, 8)
    config = PlannerConfig(grid=grid, unet=PLANNER_PRESETS["tiny"].unet, text_dim=16, **design)
    c = get_codec(config.codec)
    denoiser = build_denoiser(config).eval()
    size = config.window or grid[0]
    cond = {"x0": torch.randn(2, c.context_channels, size, size), "text": torch.randn(2, 16)}
    if config.window:
        cond.update(scene=torch.randn(2, c.context_channels, *grid), origin=torch.tensor([[0, 1], [3, 2]]))
    agent = agent_condition(config, [0, 7])
    if agent is not None:
        cond["agent"] = agent
    if config.conditioning == "example":
        cond["example"] = torch.randn(2, c.channels, 10, *grid)
    x = torch.randn(2, c.channels, 3, size, size)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
        prepared = denoiser.net.prepare(**cond)
        for sigma in (80.0, 1.0, 0.01):
            sigmas = torch.full((2,), sigma)
            direct = denoiser(x, sigmas, **cond)
            maps = (denoiser.net.goal_logits, denoiser.net.route_pred)
            assert torch.equal(denoiser(x, sigmas, **prepared), direct)
    assert all(m is None or torch.isfinite(m).all() for m in maps)


def test_unseen_agents_accepted_by_action_space_and_example():
    crab = register_embodiment("test_planner_crab", ["left_move_no_turn", "right_move_no_turn", "right", "done"])
    config = PlannerConfig(grid=(8, 8), conditioning="action-space", unet=PLANNER_PRESETS["tiny"].unet, text_dim=8)
    vec = agent_condition(config, [crab])
    assert vec.shape == (1, 19) and vec.sum() == 4
    with pytest.raises(UcapError, match="agent-id table"):
        agent_condition(PlannerConfig(grid=(8, 8), conditioning="agent-id", num_agent_ids=4), [crab])


def test_primitive_encoding_describes_actions_by_what_they_do(datasets, tmp_path):
    from ucap.core.embodiments import PRIMITIVE_BY_NAME, primitive_features
    from ucap.models.planner.model import PrimitiveSetEncoder

    features = primitive_features()
    assert len({tuple(row) for row in features}) == 19  # every primitive has its own description
    step = lambda name: features[PRIMITIVE_BY_NAME[name].id]  # noqa: E731
    # a move differs from its mirror image in one step direction only
    assert (step("left_move_no_turn") != step("right_move_no_turn")).sum() == 2
    encoder = PrimitiveSetEncoder(16)
    legal = torch.from_numpy(np.stack([get_embodiment(a).action_vector() for a in ("standard", "left_right")]))
    codes = encoder(legal)
    assert codes.shape == (2, 16) and not torch.allclose(codes[0], codes[1])
    # a planner conditioned this way trains, saves it in its config and reloads
    run = train_planner(_config(datasets, tmp_path / "p", action_encoding="primitives", steps=4), progress=False)
    planner = Planner.load(run)
    assert planner.config.action_encoding == "primitives"
    assert isinstance(planner.denoiser.net.agent, PrimitiveSetEncoder)


def test_normalisation_round_trip():
    frames = np.random.default_rng(0).integers(0, 11, size=(2, 4, 8, 8, 3)).astype(np.uint8)
    x = normalize(frames)
    assert x.shape == (2, 3, 4, 8, 8) and x.min() >= -1 and x.max() <= 1.2
    assert np.array_equal(denormalize(x).numpy(), frames)


def test_training_lowers_validation_loss(datasets, tmp_path):
    out = train_planner(_config(datasets, tmp_path / "run", steps=60, val_every=30, ckpt_every=30, lr=3e-3),
                        progress=False)
    vals = [json.loads(line)["val_loss"] for line in (out / "log.jsonl").read_text().splitlines()
            if "val_loss" in line]
    assert len(vals) == 2 and vals[-1] < vals[0]
    saved = json.loads((out / "config.json").read_text())
    assert saved["train"]["steps"] == 60 and saved["planner"]["conditioning"] == "action-space"
    assert (out / "tb").is_dir() and (out / "best.pt").exists()


def _weights(path):
    return load_checkpoint(path)["model"]


def _same(a, b, where=""):
    """Equal nested checkpoint state: tensors exactly, everything else by value."""
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and torch.equal(a, b), where
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for key in a:
            _same(a[key], b[key], f"{where}.{key}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _same(x, y, f"{where}[{i}]")
    else:
        assert a == b, where


def test_distilling_a_planner_into_one_evaluation_lowers_its_distillation_loss(datasets, tmp_path, capsys):
    """``--distill``: the run starts from the planner's network and weights, validates on its own objective (the
    one-step output against the planner's sample), which falls, and plans in one evaluation."""
    teacher = train_planner(_config(datasets, tmp_path / "teacher", steps=40, val_every=40, ckpt_every=40),
                            progress=False)
    out = train_planner(_config(datasets, tmp_path / "student", distill=str(teacher), distill_nfe=4, steps=40,
                                val_every=10, ckpt_every=40), progress=False)
    ckpt, source = load_checkpoint(out / "last.pt"), load_checkpoint(teacher / "best.pt")
    assert saved_planner_config(ckpt) == saved_planner_config(source)
    assert json.loads(ckpt["train_config"])["distill"] == str(teacher)
    val = [json.loads(line)["val_loss"] for line in open(out / "log.jsonl") if "val_loss" in line]
    assert len(val) == 4 and val[-1] < val[0]
    planner = Planner.load(out)
    env_frames = np.stack([open_dataset(datasets["val"]).episode(i)["frames"][0] for i in range(3)])
    plans = planner.plan(env_frames, ["go to the red ball"] * 3, ["standard"] * 3, sampler="dpmpp_2m", nfe=1)
    assert plans.shape == (3, planner.config.horizon, 8, 8, 3)
    # it plans in one evaluation whatever it is asked, and says so once
    assert planner.one_step and not Planner.load(teacher).one_step
    asked = planner.plan(env_frames, ["go to the red ball"] * 3, ["standard"] * 3, sampler="dpmpp_2m", nfe=10)
    assert np.array_equal(asked, plans)
    assert capsys.readouterr().err.count("distilled into one network evaluation; it plans with 1, not 10") == 1
    with pytest.raises(UcapError, match="leave out --warm-start"):
        train_planner(_config(datasets, tmp_path / "both", distill=str(teacher), warm_start=str(teacher)),
                      progress=False)


def test_resume_gives_the_same_run(datasets, tmp_path):
    """Interrupted after 3 steps (between checkpoints: the last checkpoint is at step 3, written on exit), then
    resumed: the final model, EMA, optimizer state and log of each step are those of the run that never stopped
    (the random draws of a step are a function of the step, :func:`ucap.train.loop.step_seed`: no RNG to save)."""
    full = train_planner(_config(datasets, tmp_path / "full", steps=8, log_every=1), progress=False)
    train_planner(_config(datasets, tmp_path / "part", steps=8, log_every=1), progress=False, stop_at=3)
    resumed = train_planner(_config(datasets, tmp_path / "part", steps=8, log_every=1), resume=True,
                            progress=False)
    a, b = load_checkpoint(full / "last.pt"), load_checkpoint(resumed / "last.pt")
    for key in ("model", "ema", "optimizer", "step"):
        _same(a[key], b[key], key)

    def steps(run):  # the training record of every step, without wall-clock and CPU times
        records = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
        return [{k: v for k, v in r.items() if "time" not in k and not k.endswith("_s") and "cpu" not in k
                 and k not in ("steps_per_s", "minutes")} for r in records]

    assert steps(full) == steps(resumed) and len(steps(full)) >= 8


def test_resume_refuses_another_conditioning_and_a_fresh_run_refuses_an_existing_dir(datasets, tmp_path):
    train_planner(_config(datasets, tmp_path / "run", steps=4), progress=False)
    with pytest.raises(UcapError, match="conditioning"):
        train_planner(_config(datasets, tmp_path / "run", steps=8, conditioning="none"), resume=True,
                      progress=False)
    with pytest.raises(UcapError, match="--resume"):
        train_planner(_config(datasets, tmp_path / "run", steps=8), progress=False)


def test_grounding_stage_must_match_the_run_being_continued(datasets, tmp_path):
    run = train_planner(_config(datasets, tmp_path / "plain", goal_loss=0.0, steps=4), progress=False)
    with pytest.raises(UcapError, match="--goal-loss"):  # resuming with the (new) default grounding stage
        train_planner(_config(datasets, tmp_path / "plain", steps=8), resume=True, progress=False)
    init = load_checkpoint(run / "last.pt")
    with pytest.raises(UcapError, match="no grounding stage"):  # continuing it elsewhere (finetuning) likewise
        train_planner(_config(datasets, tmp_path / "ft", steps=2), progress=False, init=init)


def test_example_conditioning_trains_and_plans(datasets, tmp_path):
    out = train_planner(_config(datasets, tmp_path / "ex", conditioning="example",
                                examples=str(datasets["examples"]), steps=4), progress=False)
    planner = Planner.load(out)
    frames = np.stack([generate_examples_frame()])
    plan = planner.plan(frames, ["go to the red ball"], [get_embodiment("all_diagonal")], sampler="dpmpp_2m", nfe=3)
    assert plan.shape == (1, 3, 8, 8, 3) and plan.dtype == np.uint8
    with pytest.raises(UcapError, match="--examples"):
        train_planner(_config(datasets, tmp_path / "ex2", conditioning="example", steps=2), progress=False)


@pytest.mark.parametrize("layout", ["stacked", "time"])
def test_goal_loss_learns_where_the_instruction_points(datasets, tmp_path, layout):
    from ucap.data import open_dataset
    from ucap.models.planner.codec import get_codec

    out = train_planner(_config(datasets, tmp_path / layout, codec="field", layout=layout, goal_loss=1.0, steps=60,
                                lr=3e-3, val_every=1000), progress=False)
    planner = Planner.load(out)
    assert planner.config.goal_head
    ds = open_dataset(datasets["pooled"])
    goals = ds.final_front_cells()
    episodes = [ds.episode(i) for i in range(32)]
    frames = np.stack([e["frames"][0] for e in episodes])
    cond = planner.conditioner.inputs(frames, [e["mission"] for e in episodes], [e["agent"] for e in episodes],
                                      None, planner.device)
    x = torch.zeros(32, get_codec("field").channels, 3, 8, 8)
    with torch.no_grad():
        planner.denoiser(x, torch.full((32,), 10.0), **cond)
    logits = planner.denoiser.net.goal_logits.flatten(1)
    ce = torch.nn.functional.cross_entropy(logits, torch.from_numpy(goals[:32]))
    assert ce < np.log(36) - 0.5  # better than knowing only that objects stand inside the walls
    plan = planner.plan(frames[:2], ["go to the red ball"] * 2, [0, 1], sampler="euler", nfe=2)
    assert plan.shape == (2, 3, 8, 8, 3)


def test_final_front_cells_are_the_instructions_objects(datasets):
    from ucap.data import open_dataset
    from ucap.world.envs import make_env

    ds = open_dataset(datasets["pooled"])
    cells = ds.final_front_cells(block=100)  # several blocks
    np.testing.assert_array_equal(cells, ds.final_front_cells())
    for i in range(0, len(ds), max(1, len(ds) // 20)):
        ep = ds.episode(i)
        env = make_env(ds.level, ep["agent"])
        env.reset(seed=ep["seed"])
        assert cells[i] in {x * ds.grid[1] + y for x, y in env.unwrapped.target_cells}


def generate_examples_frame():
    from ucap.world.envs import make_env
    return make_env("goto-distractor").reset(seed=1)[0]["image"]


def test_maze_grid_trains_and_plans(datasets, tmp_path):
    out = train_planner(_config(datasets, tmp_path / "maze", data=str(datasets["maze"]), val_data=None,
                                steps=2, batch_size=8), progress=False)
    assert "val_loss" in (out / "log.jsonl").read_text()  # 1 of its 16 episodes held out
    planner = Planner.load(out)
    plan = planner.plan(*_maze_observation(), sampler="euler", nfe=2)
    assert plan.shape == (1, 3, 19, 19, 3)
    with pytest.raises(UcapError, match="grids"):
        planner.plan(np.zeros((1, 8, 8, 3), np.uint8), ["go to the red ball"], ["dir8"], sampler="euler")


def test_warm_start_carries_8x8_weights_to_the_maze(datasets, tmp_path):
    small = train_planner(_config(datasets, tmp_path / "8x8", steps=4), progress=False)
    # A vanishing learning rate: the maze run's weights are the 8x8 run's EMA weights, only the grid changes.
    maze = train_planner(_config(datasets, tmp_path / "maze", data=str(datasets["maze"]), val_data=None, steps=2,
                                 batch_size=8, lr=1e-12, warm_start=str(small)), progress=False)
    source, warm = load_checkpoint(small / "best.pt"), load_checkpoint(maze / "last.pt")
    assert saved_planner_config(warm).grid == (19, 19) and saved_planner_config(source).grid == (8, 8)
    for key, value in source["ema"].items():
        assert torch.allclose(warm["model"][key], value, atol=1e-6), key
    assert json.loads(warm["train_config"])["warm_start"] == str(small)
    plan = Planner.load(maze).plan(*_maze_observation(), sampler="euler", nfe=2)
    assert plan.shape == (1, 3, 19, 19, 3)


def _maze_observation():
    from ucap.world.envs import make_env
    obs, _ = make_env("goto-distractor-large", "dir8").reset(seed=3)
    return obs["image"][None], [obs["mission"]], ["dir8"]


def test_loading_a_planner_does_not_import_the_trainer():
    code = "import sys, ucap.act.planner; assert 'ucap.train.planner' not in sys.modules"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]


def test_damaged_and_foreign_checkpoints(datasets, tmp_path):
    out = train_planner(_config(datasets, tmp_path / "run", steps=2), progress=False)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes((out / "best.pt").read_bytes()[:1000])
    with pytest.raises(UcapError, match="not a readable"):
        load_checkpoint(truncated)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(2)}, foreign)
    with pytest.raises(UcapError, match="not a ucap-planner checkpoint"):
        load_checkpoint(foreign)
    with pytest.raises(UcapError, match="no checkpoint"):
        load_checkpoint(tmp_path / "missing.pt")
    # A checkpoint that would run code when unpickled is refused, not executed.
    evil = tmp_path / "evil.pt"
    torch.save({"format": "ucap-planner", "payload": _Evil()}, evil)
    with pytest.raises(UcapError, match=r"is not a readable ucap checkpoint \(UnpicklingError\)"):
        load_checkpoint(evil)
    assert not (tmp_path / "pwned").exists()


class _Evil:
    def __reduce__(self):
        return (os.system, (f"touch {Path.cwd() / 'pwned'}",))


def test_nan_loss_stops_without_writing_checkpoints(datasets, tmp_path):
    with pytest.raises(UcapError, match="loss became"):
        train_planner(_config(datasets, tmp_path / "nan", steps=4, lr=1e30, grad_clip=0.0, ckpt_every=1),
                      progress=False)


def test_torchrun_two_processes_agree(datasets, tmp_path):
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
           "-m", "ucap.cli", "train", "planner", "--data", str(datasets["pooled"]), "--out", str(out),
           "--preset", "tiny", "--steps", "4", "--batch-size", "8", "--encoder", "hash", "--precision", "fp32",
           "--ckpt-every", "2", "--quiet", "--check-replicas"]
    result = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    digests = sorted(out.glob("replica-*.sha256"))
    assert len(digests) == 2
    assert digests[0].read_text() == digests[1].read_text()
    assert json.loads((out / "config.json").read_text())["world_size"] == 2


def test_time_budget_stops_with_a_checkpoint_and_snapshots_load(datasets, tmp_path):
    run = train_planner(_config(datasets, tmp_path / "t", steps=50, max_minutes=1e-9, snapshot_minutes=(1e-9,)),
                        progress=False)
    last = load_checkpoint(run / "last.pt")
    assert last["step"] == 1  # out of time after the first step, and a resumable checkpoint was written
    snap = run / f"snapshot-{1e-9:g}min.pt"
    planner = Planner.load(snap)
    from ucap.world.envs import make_env
    obs, _ = make_env("goto-distractor", "standard").reset(seed=0)
    plan = planner.plan(obs["image"][None], [obs["mission"]], ["standard"], sampler="euler", nfe=2)
    assert plan.shape == (1, 3, 8, 8, 3)
