"""The reproduction pipelines: end to end at a tiny size, content caching, and both executors."""

import csv
import json

import pytest

from ucap.experiments.executor import LocalExecutor, run_pipeline
from ucap.experiments.graph import Builder
from ucap.experiments.presets import get_preset
from ucap.experiments.reproduce import reproduce
from ucap.experiments.stages import Stage
from ucap.experiments.table1 import ROWS
from ucap.methods import INFERENCE_PRESETS, InferenceConfig
from ucap.planner.train import TrainConfig, apply_preset

TINY = {
    "data": "smoke", "episodes": 4, "finetune_steps": 4,
    "planner": {"preset": "tiny", "codec": "field", "layout": "stacked", "encoder": "hash", "steps": 6,
                "batch_size": 8, "val_every": 6, "ckpt_every": 6, "warmup": 0, "val_batches": 1},
    "ivd": {"steps": 10, "channels": 8, "batch_size": 32, "val_every": 10, "ckpt_every": 10, "warmup": 0},
    "il": {"steps": 4, "channels": 8, "batch_size": 16, "encoder": "hash", "val_every": 4, "ckpt_every": 4,
           "warmup": 0, "val_batches": 1},
    "nfe_grid": (3,),
}


def _stage_times(root):
    return {p.parent.name: p.stat().st_mtime_ns for p in (root / "stages").glob("*/stage.json")}


@pytest.fixture(scope="module")
def table1(tmp_path_factory):
    out = tmp_path_factory.mktemp("table1")
    lines = []
    paths = reproduce("table1", "goto-distractor", "demo", out, workers=2, overrides=TINY, report=lines.append)
    return out, paths, lines


def test_table1_has_every_row_and_column(table1):
    out, paths, _ = table1
    assert [p.name for p in paths] == ["table1.md", "table1.csv"]
    rows = list(csv.DictReader(open(out / "table1.csv")))
    assert [r["method"] for r in rows] == ROWS
    for r in rows:
        for column in ("id", "ood", "paper_id", "paper_ood"):
            assert 0.0 <= float(r[column]) <= 1.0
    md = (out / "table1.md").read_text()
    assert all(row in md for row in ROWS) and "0.892 (0.053)" in md  # the paper's UCAP number beside ours
    # Every evaluation used the shared protocol: the test stream and the step budget of the level.
    reports = [json.loads(p.read_text()) for p in (out / "stages").glob("evaluate-*/report.json")]
    assert reports and {r["config"]["budget"] for r in reports} == {18}
    assert len({tuple(r["config"]["first_seeds"]) for r in reports}) == 1
    # UCAP plans as the demo preset says: few-step plans snapped to feasible successors, replanned every action.
    planned = [r["config"]["inference"] for r in reports if "inference" in r["config"]]
    assert planned and {(i["sampler"], i["nfe"], i["snap"], i["execute"]) for i in planned} == {
        ("dpmpp_2m", 3, "feasible", 1)}


def test_paper_preset_plans_as_the_paper():
    builder = Builder("goto-distractor", get_preset("paper"))
    inference = InferenceConfig(**builder.evaluate(builder.planner(0), ["standard"]).config["inference"])
    assert inference == INFERENCE_PRESETS["reference"]
    assert (inference.sampler, inference.nfe, inference.snap, inference.execute) == ("heun", None, "none", None)
    nfe = builder.evaluate(builder.planner(0), ["standard"], sampler="dpmpp_2m", nfe=5).config["inference"]
    assert (nfe["sampler"], nfe["nfe"], nfe["snap"]) == ("dpmpp_2m", 5, "none")  # the NFE grid keeps the protocol
    train = builder.planner(0).config["train"]
    planner = apply_preset(TrainConfig(data="d", out="o", **train), set(train))
    assert (planner.codec, planner.layout, planner.goal_loss, planner.film) == ("raw", "time", 0.0, False)


def test_evaluation_keys_do_not_depend_on_the_inference_device():
    """Where an evaluation runs does not name its result: its stages are shared across machines."""
    def key(device, **overrides):
        builder = Builder("goto-distractor", get_preset("demo").with_overrides(
            inference=InferenceConfig(device=device, **overrides)), device="cpu")
        return builder.evaluate(builder.planner(0), ["standard"]).key

    assert key("cpu") == key("cuda") == key("cuda:1") == key("auto")
    assert key("auto", nfe=5) != key("auto")  # settings that change results do change it


def test_cache_reuses_unchanged_stages_and_rebuilds_changed_ones(table1):
    out, _, first = table1
    before = _stage_times(out)
    lines = []
    reproduce("table1", "goto-distractor", "demo", out, workers=2, overrides=TINY, report=lines.append)
    assert "0 to run" in lines[0] and _stage_times(out) == before
    # One changed setting (the IL training length): the IL stages and their evaluations are rebuilt, no others.
    changed = {**TINY, "il": {**TINY["il"], "steps": 5}}
    lines = []
    reproduce("table1", "goto-distractor", "demo", out, workers=2, overrides=changed, report=lines.append)
    after = _stage_times(out)
    assert {k: v for k, v in after.items() if k in before} == before  # nothing reused was touched
    new = set(after) - set(before)
    kinds = {name.split("-")[0] for name in new}
    assert kinds == {"il", "finetune", "evaluate"}
    assert not any(n.startswith(("planner", "ivd", "data")) for n in new)


def test_stage_keys_follow_config_and_inputs():
    a = Stage("data", {"preset": "tiny"})
    b = Stage("ivd", {"steps": 1}, {"data": a})
    assert b.key == Stage("ivd", {"steps": 1}, {"data": Stage("data", {"preset": "tiny"})}).key
    assert b.key != Stage("ivd", {"steps": 2}, {"data": a}).key
    assert b.key != Stage("ivd", {"steps": 1}, {"data": Stage("data", {"preset": "demo"})}).key  # input changed


def test_failed_stage_is_reported_and_not_marked_done(tmp_path):
    bad = Stage("evaluate", {"level": "goto-distractor", "agents": ["standard"], "episodes": 2, "method": "il"},
                {"model": Stage("il", {"missing": True})})
    with pytest.raises(Exception, match="failed"):
        run_pipeline([bad.inputs["model"]], tmp_path, LocalExecutor(1), report=lambda _: None)
    assert not bad.inputs["model"].done(tmp_path)


class _Recording:
    """An executor that records submission order and marks stages done without running them."""

    def __init__(self, root):
        self.root, self.submitted = root, []

    def submit(self, stage, root):
        self.submitted.append(stage.kind)
        stage.path(root).mkdir(parents=True)
        (stage.path(root) / "stage.json").write_text(json.dumps({"result": {}}))
        return stage

    def wait_any(self, futures):
        return futures[:1]

    def outcome(self, future):
        return None

    def close(self):
        pass


def test_ready_stages_are_submitted_longest_first(tmp_path):
    data = Stage("data", {"preset": "tiny"})
    stages = [Stage("evaluate", {"n": 1}, {"data": data}), Stage("il", {"n": 2}, {"data": data}),
              Stage("planner", {"n": 3}, {"data": data}), Stage("evaluate", {"n": 4}, {"data": data})]
    executor = _Recording(tmp_path)
    run_pipeline(stages, tmp_path, executor, report=lambda _: None)
    assert executor.submitted == ["data", "planner", "il", "evaluate", "evaluate"]
    assert all(s.done(tmp_path) for s in stages)


def test_ray_executor_runs_stages_on_a_local_runtime(tmp_path):
    pytest.importorskip("ray")
    from ucap.experiments.executor import RayExecutor
    builder = Builder("goto-distractor", get_preset("demo").with_overrides(**TINY), device="cpu")
    stages = [builder.ivd("standard"), builder.ivd("wsad")]
    results = run_pipeline(stages, tmp_path, RayExecutor("local"), report=lambda _: None)
    assert all(s.done(tmp_path) for s in stages)
    assert all(0.0 <= results[s.key]["val_accuracy"] <= 1.0 for s in stages)
