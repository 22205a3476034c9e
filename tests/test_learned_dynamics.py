"""The learned dynamics model (ucap.models.dynamics): what it learns, what it does not claim, and that the default
inference runs on it alone."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import run_main

from ucap.act import snap
from ucap.act.methods import InferenceConfig, PlanningController, build_method, method_dynamics, oracle_frames
from ucap.core.embodiments import IN_DISTRIBUTION, OUT_OF_DISTRIBUTION, PAPER_AGENTS, get_embodiment
from ucap.core.errors import UcapError
from ucap.data import GenerationConfig, generate
from ucap.data.store import open_dataset
from ucap.eval.evaluate import evaluate
from ucap.models import dynamics
from ucap.models.dynamics import TRUE_DYNAMICS, LearnedDynamics, _with_pose
from ucap.world import frames
from ucap.world.envs import make_env
from ucap.world.seeds import split_seeds

LEVEL = "goto-distractor"
#: Reverser's moves under a name of its own: the zero-shot pipeline registers "reverser" with its action set's id.
REVERSER = ("reverser_like", ["right", "backward", "turn_around", "pickup", "drop", "toggle", "done"])


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """Small train sets of the training agents (0-5), val sets of all 8, and 10 episodes of reverser."""
    root = tmp_path_factory.mktemp("dynamics-data")
    paths = {}
    for agent in PAPER_AGENTS:
        name = get_embodiment(agent).name
        if agent in IN_DISTRIBUTION:
            paths[f"{name}-train"] = generate(GenerationConfig(LEVEL, name, 80), root / f"{name}-train.zarr", workers=1)
        paths[f"{name}-val"] = generate(GenerationConfig(LEVEL, name, 20, split="val"), root / f"{name}-val.zarr",
                                        workers=1)
    spec = f"{REVERSER[0]}={','.join(REVERSER[1])}"
    paths["reverser-train"] = generate(GenerationConfig(LEVEL, spec, 10), root / "reverser-train.zarr", workers=1)
    return paths


@pytest.fixture(scope="module")
def model(data):
    return LearnedDynamics.fit([data[f"{get_embodiment(a).name}-train"] for a in IN_DISTRIBUTION])


def test_learned_from_the_training_agents_alone_it_predicts_every_agents_next_pose(model, data):
    assert model.meta["sources"][0]["agents"] == [get_embodiment(IN_DISTRIBUTION[0]).name]
    assert {s["agents"][0] for s in model.meta["sources"]} == {get_embodiment(a).name for a in IN_DISTRIBUTION}
    for agent in PAPER_AGENTS:  # agents 6-7 included: none of their transitions was learned from
        name = get_embodiment(agent).name
        assert model.accuracy(data[f"{name}-val"])[name] >= 0.99, name
    for agent in OUT_OF_DISTRIBUTION:  # their moves and turns all occur in the training agents' data
        assert all(model.known(a) for a in get_embodiment(agent).actions if a not in (3, 4, 5, 6))


def test_wherever_it_claims_to_know_it_agrees_with_the_true_table(model):
    """Every pose of every layout, every primitive of every paper agent: an answer is the true one."""
    answered = 0
    for seed in split_seeds(LEVEL, "val", 6):
        env = make_env(LEVEL, "standard")
        frame = env.reset(seed=seed)[0]["image"]
        for x, y in np.argwhere(model.enterable(frame) | (frame[..., 0] == 10)):
            for heading in range(4):
                posed = _with_pose(frame, (int(x), int(y), heading))
                layout = posed.copy()
                layout[x, y] = frames.under_agent(posed, x, y)
                for action in sorted({a for agent in PAPER_AGENTS for a in get_embodiment(agent).actions}):
                    predicted = model.next_pose(layout, (int(x), int(y), heading), action)
                    truth = TRUE_DYNAMICS.successor(posed, action)
                    if predicted is not None and truth is not None:
                        answered += 1
                        assert predicted == frames.pose_of(truth), (seed, x, y, heading, action)
    assert answered > 1000


def test_in_the_maze_it_learns_that_a_toggle_opens_the_door_in_front(tmp_path):
    """The maze's doors are closed: an agent gets out of its room only by toggling one. Learned from the standard
    agent's maze episodes, the model predicts every next frame of others, doors included, as they happened;
    saved and loaded, it predicts the same (a model that knew poses alone left the fully learned maze agent
    in its first room: 0.22 against 0.75 with the true table, 32 validation episodes). Cells are compared by
    object and state: a frame hides the colour of the door the agent stands in."""
    maze = "goto-distractor-large"
    train = generate(GenerationConfig(maze, "standard", 24), tmp_path / "train.zarr", workers=1)
    val = generate(GenerationConfig(maze, "standard", 8, split="val"), tmp_path / "val.zarr", workers=1)
    model = LearnedDynamics.fit([train])
    again = LearnedDynamics.from_dict(json.loads(json.dumps(model.to_dict())))
    toggle = get_embodiment("standard").actions[5]
    opened = answered = 0
    for _, episode, actions in dynamics.episodes(open_dataset(val)):
        for before, after, action in zip(episode[:-1], episode[1:], actions):
            predicted = model.successor(before, int(action))
            if predicted is None:
                continue
            answered += 1
            kinds = after[..., [0, 2]]
            assert np.array_equal(predicted[..., [0, 2]], kinds)
            assert np.array_equal(again.successor(before, int(action))[..., [0, 2]], kinds)
            opened += int(action) == toggle and not np.array_equal(before, after)
    assert opened > 0 and answered > 100


def test_a_new_primitive_is_unknown_until_a_few_episodes_of_its_agent(model, data):
    assert "turn_around" in model.unknown_actions(REVERSER[0]) and not model.known(13)
    with_reverser = LearnedDynamics.fit([*(data[f"{get_embodiment(a).name}-train"] for a in IN_DISTRIBUTION),
                                         data["reverser-train"]])
    assert with_reverser.known(13) and "turn_around" not in with_reverser.unknown_actions(REVERSER[0])
    # The search never goes where the model does not know: reverser's unknown turn_around is never proposed.
    frame = make_env(LEVEL, REVERSER[0]).reset(seed=0)[0]["image"]
    step = model.pose_steps(frame, get_embodiment(REVERSER[0]))
    assert all(action != 13 for action, _ in step(frames.pose_of(frame)))
    assert any(action == 13 for action, _ in with_reverser.pose_steps(frame, get_embodiment(REVERSER[0]))(
        frames.pose_of(frame)))


def test_what_it_learns_after_it_was_asked_changes_its_answers(data):
    """Its predictions are memoised for speed; counting more transitions clears them."""
    from ucap.data.store import open_dataset

    learning = LearnedDynamics.fit([data[f"{get_embodiment(a).name}-train"] for a in IN_DISTRIBUTION])
    frame = make_env(LEVEL, REVERSER[0]).reset(seed=0)[0]["image"]
    pose = frames.pose_of(frame)
    assert learning.next_pose(frame, pose, 13) is None and learning.successor(frame, 13) is None  # asked: unknown
    for _, episode_frames, actions in dynamics.episodes(open_dataset(data["reverser-train"])):
        learning.observe(episode_frames, actions)
    taught = LearnedDynamics.fit([*(data[f"{get_embodiment(a).name}-train"] for a in IN_DISTRIBUTION),
                                  data["reverser-train"]])
    assert learning.next_pose(frame, pose, 13) == taught.next_pose(frame, pose, 13) is not None
    assert np.array_equal(learning.successor(frame, 13), taught.successor(frame, 13))
    assert dict(learning.stopped) == dict(taught.stopped)


def test_reach_with_the_learned_dynamics_takes_only_legal_steps_on_random_and_teleporting_plans(model):
    rng = np.random.default_rng(0)
    for agent in PAPER_AGENTS:
        emb = get_embodiment(agent)
        env = make_env(LEVEL, emb)
        for seed in split_seeds(LEVEL, "val", 3):
            current = env.reset(seed=seed)[0]["image"]
            free = np.argwhere(current[..., 0] == 1)
            teleport = _with_pose(current, (*map(int, free[rng.integers(len(free))]), int(rng.integers(4))))
            noise = rng.integers(0, 11, size=current.shape).astype(np.uint8)
            for plan in (np.stack([teleport] * 3), np.stack([noise] * 3)):
                reached = snap.reach_plan(plan, current, emb, model)
                chain = [current, *reached]
                for before, after in zip(chain, chain[1:]):
                    assert snap.feasible(before, after, emb, TRUE_DYNAMICS) or np.array_equal(before, after)


def test_saved_and_loaded_it_is_the_same_model_and_a_damaged_file_is_one_clear_error(model, data, tmp_path):
    path = model.save(tmp_path / "run")
    again = LearnedDynamics.load(tmp_path / "run")
    assert again.to_dict() == model.to_dict()
    name = get_embodiment(OUT_OF_DISTRIBUTION[0]).name
    assert again.accuracy(data[f"{name}-val"]) == model.accuracy(data[f"{name}-val"])
    path.write_text(json.dumps({"format": "ucap-dynamics", "motion": [[1, 2]]}))
    with pytest.raises(UcapError, match="damaged dynamics model"):
        LearnedDynamics.load(path)
    path.write_text("{")
    with pytest.raises(UcapError, match="not readable as a dynamics model"):
        LearnedDynamics.load(path)
    with pytest.raises(UcapError, match="no dynamics model"):
        LearnedDynamics.load(tmp_path / "nowhere")


def test_train_dynamics_command_reports_accuracy_and_keeps_other_directories(data, tmp_path):
    train = ",".join(str(data[f"{get_embodiment(a).name}-train"]) for a in IN_DISTRIBUTION)
    val = data[f"{get_embodiment(OUT_OF_DISTRIBUTION[1]).name}-val"]
    done = run_main(["train", "dynamics", "--data", train, "--val-data", val, "--out", tmp_path / "dyn", "--quiet"])
    assert done.returncode in (0, None), done.stderr
    assert "all_diagonal" in done.stdout and "next-pose accuracy" in done.stdout
    assert LearnedDynamics.load(tmp_path / "dyn").meta["accuracy"]["all_diagonal"] >= 0.99
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    refused = run_main(["train", "dynamics", "--data", train, "--out", mine, "--quiet"])
    assert refused.returncode == 1 and "not an empty directory" in refused.stderr
    assert (mine / "notes.txt").read_text() == "keep me" and len(list(mine.iterdir())) == 1


def _raise(*args, **kwargs):
    raise AssertionError("the hand-coded transition table was used")


def test_the_default_method_runs_with_the_hand_coded_transition_functions_disabled(monkeypatch):
    for name in ("step_frame", "pose_steps", "move_offset"):
        monkeypatch.setattr(frames, name, _raise)
    for name in ("step_frame", "pose_steps"):
        monkeypatch.setattr(dynamics, name, _raise)
    for name in ("enterable", "pose_steps", "successor"):
        monkeypatch.setattr(dynamics.TrueDynamics, name, _raise)
    method = build_method(LEVEL, planner="pretrained:goto-distractor", ivd="pretrained:goto-distractor")
    assert method.config["dynamics"] == "learned" and method.config["inference"]["snap"] == "reach_cell"
    report = evaluate(LEVEL, ["standard", "left_right"], method.make, method.name, episodes=4, split="val")
    for result in report["results"].values():
        assert result["success_rate"] > 0 and result["plan_diagnostics"]["feasible_rate"] is not None
    with pytest.raises(AssertionError, match="hand-coded transition table"):  # the flag away does use it
        true = build_method(LEVEL, planner="pretrained:goto-distractor", ivd="pretrained:goto-distractor",
                            inference=InferenceConfig(dynamics="true"))
        evaluate(LEVEL, ["standard"], true.make, true.name, episodes=1, split="val")


def test_snapping_without_a_dynamics_model_says_how_to_get_one():
    with pytest.raises(UcapError, match="learned dynamics model: give --dynamics-model"):
        method_dynamics(InferenceConfig())
    assert method_dynamics(InferenceConfig(snap="none", candidates=1)) is None  # plans as sampled need none
    with pytest.raises(UcapError, match="need a dynamics model"):
        PlanningController("ucap", oracle_frames(), {}, InferenceConfig())


def test_the_oracle_ceiling_walks_to_where_the_grounding_points():
    method = build_method(LEVEL, planner="pretrained:goto-distractor", grounded_path=True)
    assert method.config["knowledge"] == "oracle"
    report = evaluate(LEVEL, ["standard", "wsad"], method.make, method.name, episodes=8, split="val")
    assert all(r["success_rate"] >= 0.85 for r in report["results"].values()), report["results"]
    with pytest.raises(UcapError, match="give --planner"):
        build_method(LEVEL, grounded_path=True)
