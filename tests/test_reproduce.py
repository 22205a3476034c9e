"""The reproduction pipelines: end to end at a tiny size, content caching, and both executors."""

import csv
import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
import torch

from ucap.act.methods import INFERENCE_PRESETS, InferenceConfig
from ucap.core.embodiments import get_embodiment
from ucap.core.errors import UcapError
from ucap.experiments.executor import LocalExecutor, run_pipeline
from ucap.experiments.graph import Builder
from ucap.experiments.presets import get_preset
from ucap.experiments.reproduce import reproduce
from ucap.experiments.stages import Stage, recipe
from ucap.experiments.table1 import CEILING, KNOWLEDGE, ORACLE, ROWS
from ucap.train.planner import TrainConfig, apply_preset

TINY = {
    "data": "smoke", "episodes": 2, "finetune_steps": 4,
    "planner": {"preset": "tiny", "codec": "field", "layout": "stacked", "encoder": "hash", "steps": 6,
                "batch_size": 8, "val_every": 6, "ckpt_every": 6, "warmup": 0, "val_batches": 1},
    "ivd": {"steps": 10, "channels": 8, "batch_size": 32, "val_every": 10, "ckpt_every": 10, "warmup": 0},
    "il": {"steps": 4, "channels": 8, "batch_size": 16, "encoder": "hash", "val_every": 4, "ckpt_every": 4,
           "warmup": 0, "val_batches": 1, "snapshot_steps": (2, 4)},
    "nfe_grid": (3,),
    # The presets' inference at the fewest network evaluations and 2 candidates, not 4 (sampling is most of a tiny
    # evaluation's time; tests/test_candidates.py and test_steer.py hold the choice among candidates).
    "inference": InferenceConfig(nfe=3, candidates=2),
}


def _stage_times(root):
    return {p.parent.name: p.stat().st_mtime_ns for p in (root / "stages").glob("*/stage.json")}


CRAB = "crab=left_move_no_turn,right_move_no_turn,forward,backward,done"
#: Two training agents, one of them new (defined here, then sent to the spawned workers), and one held out: every
#: row and stage kind of the paper's split at a third of its data and stages.
SPLIT = {"train_agents": f"standard,{CRAB}", "heldout_agents": "left_right"}


@pytest.fixture(scope="module")
def table1(tmp_path_factory):
    out = tmp_path_factory.mktemp("table1")
    lines = []
    paths = reproduce("table1", "goto-distractor", "demo", out, workers=2, overrides=TINY, report=lines.append,
                      **SPLIT)
    return out, paths, lines


def test_table1_has_every_row_and_column(table1):
    out, paths, _ = table1
    assert [p.name for p in paths] == ["table1.md", "table1.csv", "learning-curves.csv", "learning-curves.png"]
    rows = list(csv.DictReader(open(out / "table1.csv")))
    assert [r["method"] for r in rows] == ROWS and [r["knowledge"] for r in rows] == [KNOWLEDGE[m] for m in ROWS]
    for r in rows:
        for column in ("id", "ood") + (("paper_id", "paper_ood") if r["paper_id"] else ()):
            assert 0.0 <= float(r[column]) <= 1.0
        # the budget per model: finetuned rows add the finetuning run to their pooled model's
        planner = "UCAP" in r["method"] or r["method"] in (ORACLE, CEILING)  # the ceilings read its grounding
        steps = (TINY["planner"]["steps"] if planner else TINY["il"]["steps"]) + (
            TINY["finetune_steps"] if "Finetuned" in r["method"] else 0)
        assert float(r["steps"]) == steps and 0 < float(r["best_step"]) <= steps
        assert float(r["cpu_minutes"]) > 0 and float(r["samples"]) > 0
    assert not [r for r in rows if r["method"].endswith("(ours)") and r["paper_id"]]  # no paper number for ours
    assert rows[ROWS.index("UCAP (action-space)")]["ivd_cpu_minutes"]
    curves = list(csv.DictReader(open(out / "learning-curves.csv")))  # IL rows: snapshots at steps 2 and 4
    assert {r["method"] for r in curves} == {"IL-SA-Small", "IL-SA-Large (upper bound)", "IL-CA-Union", "IL-CA-AH",
                                             "IL-CA-Union, no grounding stage (ours)"}
    assert all(0 <= float(r["val_success"]) <= 1 for r in curves)
    for method in {r["method"] for r in curves}:  # later snapshots, more CPU time
        minutes = [float(r["cpu_minutes"]) for r in curves if r["method"] == method]
        assert len(minutes) == 2 and 0 < minutes[0] <= minutes[1]
    md = (out / "table1.md").read_text()
    assert all(row in md for row in ROWS) and "0.892 (0.053)" in md  # the paper's UCAP number beside ours
    # Every evaluation used the shared protocol: the test stream and the step budget of the level.
    reports = [json.loads(p.read_text()) for p in (out / "stages").glob("evaluate-*/report.json")]
    assert reports and {r["config"]["budget"] for r in reports} == {18}
    tests = [r for r in reports if r["config"]["split"] == "test"]
    assert len({tuple(r["config"]["first_seeds"]) for r in tests}) == 1
    assert {r["config"]["split"] for r in reports} == {"test", "val"}  # learning curves on validation layouts
    # UCAP plans as TINY says (the efficient protocol at 3 NFE): few-step plans replaced by the agent's chain to where they end, replanned
    # every action; the one-step snapping row; its learned parts alone as the paper does (no snapping, 3 actions).
    planned = [r["config"]["inference"] for r in reports if "inference" in r["config"]]
    assert planned and {(i["sampler"], i["nfe"], i["snap"], i["execute"], i["dynamics"]) for i in planned} == {
        ("dpmpp_2m", 3, "reach_cell", 1, "learned"), ("dpmpp_2m", 3, "feasible", 1, "learned"),
        ("dpmpp_2m", 3, "none", 3, "learned"), ("dpmpp_2m", 3, "reach_cell", 1, "true")}
    # Every snapped row learned its dynamics from its planner's training data: the pooled agents' for the pooled
    # planner and its finetuned ones, procedural-train for the procedural planner.
    snapped = [r for r in reports if r["config"].get("dynamics") == "learned"]
    assert snapped and len({r["config"]["dynamics_model"] for r in snapped}) == 2
    assert sorted(json.loads((p / "stage.json").read_text())["config"]["dataset"]
                  for p in (out / "stages").glob("dynamics-*")) == ["pooled-train", "procedural-train"]
    dynamics = next((out / "stages").glob("dynamics-*"))
    assert set(json.loads((dynamics / "stage.json").read_text())["result"]["accuracy"]) == {
        "standard", "crab", "left_right"}
    # the ceilings: the oracle's search on the true dynamics, the learned one's on the pooled planner's dynamics
    ceilings = {r["method"]: r["config"] for r in reports if "knowledge" in r["config"]}
    assert set(ceilings) == {"grounded-path", "learned-path"}
    assert ceilings["grounded-path"]["knowledge"] == "oracle" and ceilings["learned-path"]["knowledge"] == "learned"
    assert ceilings["learned-path"]["dynamics_model"] in {r["config"]["dynamics_model"] for r in snapped}



def test_table1_with_a_new_agent_and_its_own_split(table1, fresh_registry):
    """--train-agents/--heldout-agents: the datasets, pools, models and columns of the agents given, a new one
    included."""
    out, paths, _ = table1
    assert "training agents standard, crab, held out left_right" in paths[0].read_text()
    data = next((out / "stages").glob("data-*")) / "goto-distractor"
    assert sorted(p.name for p in data.glob("*.zarr")) == sorted(
        [f"{a}-{d}.zarr" for a in ("standard", "crab", "left_right") for d in ("train", "val", "large")]
        + ["pooled-train.zarr", "pooled-val.zarr", "examples.zarr", "procedural-train.zarr"])
    from ucap.data.store import open_dataset
    assert open_dataset(data / "pooled-train.zarr").summary(verify=False)["agents"] == {"standard": 40, "crab": 40}
    evaluated = {a for p in (out / "stages").glob("evaluate-*/report.json")
                 for a in json.loads(p.read_text())["results"]}
    assert evaluated == {"standard", "crab", "left_right"}
    # The agent's definition is part of every key: redefined, it is another dataset.
    key = Builder("goto-distractor", get_preset("demo"), train_agents=f"standard,{CRAB}").data.key
    fresh_registry()
    other = Builder("goto-distractor", get_preset("demo"), train_agents=f"standard,{CRAB},right")  # one more action
    assert get_embodiment("crab").actions == (16, 17, 2, 18, 6, 1) and other.data.key != key
    assert other.heldout_agents == ["left_right", "all_diagonal"]  # the paper's, by default


def test_zeroshot_shares_table1_stages_and_labels_new_agents_with_the_universal_ivd(table1, fresh_registry):
    from ucap.experiments.zeroshot import CHOICE_ROWS, DESIGNS, LABELLED, NEW_AGENTS, chosen_design

    out = table1[0]
    before, lines = _stage_times(out), []
    paths = reproduce(["table1", "zeroshot"], "goto-distractor", "demo", out, workers=2, overrides=TINY,
                      report=lines.append, **SPLIT)  # several pipelines, one executor: only zeroshot's own stages run
    assert [p.name for p in paths[-2:]] == ["zeroshot.md", "zeroshot.csv"] and paths[0].name == "table1.md"
    after = _stage_times(out)
    assert {k: v for k, v in after.items() if k in before} == before  # Table 1's planners and own-IVD cells reused
    new = sorted(name.rsplit("-", 1)[0] for name in set(after) - set(before))
    # the universal IVD, evaluations, and the dynamics of each planner's training data (pooled, procedural) with
    # the first episodes of the new agents whose primitives no training agent has: reverser's turn_around,
    # wsad_diagonal's moves (standard and crab have neither)
    assert new.count("ivd") == 1 and new.count("dynamics") == 2 and new.count("fewshot-data") == 2
    assert set(new) == {"evaluate", "ivd", "dynamics", "fewshot-data"}
    rows = list(csv.DictReader(open(out / "zeroshot.csv")))
    heldout = ["left_right"]
    for method in DESIGNS:
        assert [r["agent"] for r in rows if (r["method"], r["ivd"]) == (method, "own")] == heldout
        assert [r["agent"] for r in rows if (r["method"], r["ivd"]) == (method, "universal")] == [*heldout, *NEW_AGENTS]
        labelled = [r["agent"] for r in rows if (r["method"], r["ivd"]) == (method, "dynamics")]
        assert labelled == ([*heldout, *NEW_AGENTS] if method in LABELLED else [])
    chosen_on = {(row, ivd): [r["agent"] for r in rows if (r["method"], r["ivd"]) == (row, ivd)]
                 for row in CHOICE_ROWS for ivd in ("universal", "dynamics")}  # no test agent is read for a choice
    assert len({tuple(agents) for agents in chosen_on.values()}) == 1  # both designs, both labellers: the same 4
    validation = next(iter(chosen_on.values()))
    assert len(validation) == 4 and not set(validation) & {*heldout, *NEW_AGENTS, "standard", CRAB}
    design, labeller, score = chosen_design([{**r, "success": float(r["success"])} for r in rows])
    means = {key: float(np.mean([float(r["success"]) for r in rows if (r["method"], r["ivd"]) == key]))
             for key in chosen_on}
    best = [(CHOICE_ROWS[row], ivd) for (row, ivd), m in means.items() if m == max(means.values())]
    assert (design, labeller) in best and score == pytest.approx(max(means.values()))
    assert f"Chosen on the validation embodiments and layouts: **{design}" in (out / "zeroshot.md").read_text()
    assert all(0 <= float(r["success"]) <= 1 for r in rows)
    universal = [json.loads(p.read_text()) for p in (out / "stages").glob("evaluate-*/report.json")
                 if "reverser" in json.loads(p.read_text())["results"] and "ivd" in json.loads(p.read_text())["config"]]
    assert len(universal) == len(DESIGNS) + len(LABELLED) and all(len(r["config"]["ivd"]) == 1 for r in universal)
    assert sorted(r["config"]["inference"]["label"] for r in universal) == sorted(
        ["ivd"] * len(DESIGNS) + ["dynamics"] * len(LABELLED))  # one IVD, or the dynamics over it
    own_row = next(line for line in (out / "zeroshot.md").read_text().splitlines() if "| own |" in line)
    assert own_row.endswith("| - | - | - |")  # a new agent has no data, so no IVD of its own
    from ucap.core.embodiments import register_embodiment
    crab = register_embodiment("test_planner_crab", ["left", "forward"])  # a user agent with reverser's hash id
    assert crab.id not in {get_embodiment(a).id for a in NEW_AGENTS}


def test_agents_reads_table1s_evaluations_one_column_per_agent(table1):
    """Every method on every agent is Table 1's own evaluations (UCAP's two rows, the learned ceiling, the IL
    baselines): nothing new runs, and each agent's column is its evaluation's success."""
    out = table1[0]
    before = _stage_times(out)
    paths = reproduce("agents", "goto-distractor", "demo", out, workers=1, overrides=TINY, report=lambda *_: None,
                      **SPLIT)
    assert [p.name for p in paths] == ["agents.md", "agents.csv"] and _stage_times(out) == before
    rows = {r["method"]: r for r in csv.DictReader(open(out / "agents.csv"))}
    table = {r["method"]: r for r in csv.DictReader(open(out / "table1.csv"))}
    for method, same in (("UCAP (action-space)", "UCAP (action-space)"),
                         ("UCAP (action-space), true dynamics", "UCAP (action-space), true dynamics (ours)"),
                         (CEILING, CEILING), ("IL-SA-Small", "IL-SA-Small"), ("IL-CA-Union", "IL-CA-Union"),
                         ("IL-CA-AH", "IL-CA-AH")):
        r = rows[method]
        assert r["knowledge"] == table[same]["knowledge"]
        assert float(r["id"]) == pytest.approx(float(table[same]["id"]), abs=1e-4)
        assert float(r["ood"]) == pytest.approx(float(table[same]["ood"]), abs=1e-4)
        assert float(r["left_right"]) == pytest.approx(float(r["ood"]), abs=1e-4)  # the one held-out agent
        assert float(r["id"]) == pytest.approx((float(r["standard"]) + float(r["crab"])) / 2, abs=1e-4)
    md = (out / "agents.md").read_text()
    assert "| standard | crab | left_right | training agents (2) | held out (1) |" in md


def test_a_distilling_preset_evaluates_its_planners_distilled_in_one_network_evaluation(table1, tmp_path):
    """With ``distill``, UCAP's evaluations read the pooled planner (table1's, not trained again) distilled on its
    own data, plan with one NFE, and count both runs in their budget; the NFE study and snapshots do not distil."""
    import shutil

    out = tmp_path / "out"
    shutil.copytree(table1[0], out)
    distill = {"steps": 4, "batch_size": 8, "val_every": 4, "ckpt_every": 4, "warmup": 0, "val_batches": 1}
    before = _stage_times(out)
    reproduce("agents", "goto-distractor", "demo", out, workers=2, overrides={**TINY, "distill": distill},
              report=lambda *_: None, **SPLIT)
    builder = Builder("goto-distractor", get_preset("demo").with_overrides(**TINY, distill=distill), **SPLIT)
    pooled = builder.planner(0)
    evaluation = builder.evaluate(pooled, builder.train_agents)
    distilled = evaluation.inputs["model"]
    assert distilled.kind == "distill" and distilled.inputs["model"].key == pooled.key
    assert before[pooled.path(out).name] == _stage_times(out)[pooled.path(out).name]  # the teacher is reused
    assert distilled.done(out) and evaluation.done(out) and evaluation.config["inference"]["nfe"] == 1
    report = json.loads((evaluation.path(out) / "report.json").read_text())
    assert report["config"]["inference"]["nfe"] == 1 and report["config"]["planner"] == str(distilled.path(out))
    rows = {r["method"]: r for r in csv.DictReader(open(out / "agents.csv"))}
    assert float(rows["UCAP (action-space)"]["steps"]) == TINY["planner"]["steps"] + distill["steps"]
    assert builder.evaluate(pooled, ["standard"], dynamics="true").inputs["model"].kind == "distill"
    # A finetuned planner is distilled on its own finetuning mix (the agent's episodes and the replayed pool).
    tuned = builder.finetune(pooled, "planner", "left_right")
    on_heldout = builder.evaluate(tuned, ["left_right"])
    assert on_heldout.inputs["model"].kind == "distill" and on_heldout.inputs["model"].inputs["model"].key == tuned.key
    run_pipeline([on_heldout], out, LocalExecutor(2), report=lambda _: None)
    assert on_heldout.done(out) and tuned.path(out).name in before  # table1's finetuning, reused
    examples = builder.evaluate(builder.planner(0, conditioning="example"), ["standard"], examples=True)
    run_pipeline([examples], out, LocalExecutor(2), report=lambda _: None)  # distilled with its example trajectories
    assert examples.done(out) and examples.inputs["model"].kind == "distill"
    saved = json.loads((on_heldout.inputs["model"].path(out) / "config.json").read_text())["train_config"]
    saved = json.loads(saved) if isinstance(saved, str) else saved
    assert saved["focus"] == "left_right" and saved["data"] == str(tuned.path(out) / "run-replay.zarr")
    assert builder.evaluate(pooled, ["standard"], sampler="dpmpp_2m", nfe=3).inputs["model"].key == pooled.key
    assert builder.evaluate(pooled, ["standard"], checkpoint="step2.pt").inputs["model"].key == pooled.key


def test_each_level_plans_with_its_measured_best_inference():
    quick, paper = get_preset("quick"), get_preset("paper")
    assert quick.for_level("goto-distractor").inference == InferenceConfig()
    assert quick.for_level("goto-distractor-large").inference == InferenceConfig(nfe=20, candidates=1, snap="reach")
    assert get_preset("demo").for_level("goto-distractor-large").inference.nfe == 20
    assert paper.for_level("goto-distractor-large").inference == INFERENCE_PRESETS["reference"]


def test_quick_planners_are_distilled_from_the_nfe_they_would_plan_with_on_their_level():
    """The maze's planners too (500 steps held there: docs/experiments/distillation.md); the teacher samples at
    the level's NFE, 20 in the maze, while the 8x8 stages keep the trainer's default 10 (and their keys)."""
    quick = get_preset("quick")
    for level, nfe in (("goto-distractor-large", 20), ("goto-distractor", None)):
        builder = Builder(level, quick.for_level(level))
        pooled = builder.planner(0)
        evaluation = builder.evaluate(pooled, ["standard"])
        distilled = evaluation.inputs["model"]
        assert distilled.kind == "distill" and distilled.inputs["model"].key == pooled.key
        assert distilled.config["train"].get("distill_nfe") == nfe and distilled.config["train"]["steps"] == 500
        assert evaluation.config["inference"]["nfe"] == 1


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


def test_finetuning_gives_il_and_the_planner_the_same_samples():
    """Pooled IL and planners see the same windows in different batches; so does every finetuning run."""
    builder = Builder("goto-distractor", get_preset("quick"))
    planner, il = builder.planner(0), builder.il(0, "union")
    steps = {stage.kind: builder.finetune(stage, stage.kind, "left_right").config["steps"] for stage in (planner, il)}
    assert steps == {"planner": 4000, "il": 1000}
    batch = {stage.kind: recipe(stage.kind, stage.config, stage.inputs)["batch_size"] for stage in (planner, il)}
    assert steps["planner"] * batch["planner"] == steps["il"] * batch["il"] == 256_000
    paper = Builder("goto-distractor", get_preset("paper"))  # the paper's protocol: a fixed number of steps
    assert paper.finetune(paper.planner(0), "planner", "left_right").config["steps"] == 20_000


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
    table = (out / "table1.csv").read_text()
    reproduce("table1", "goto-distractor", "demo", out, workers=2, overrides=TINY, report=lines.append, **SPLIT)
    assert "0 to run" in lines[0] and _stage_times(out) == before and (out / "table1.csv").read_text() == table
    # One changed setting (the IL training length): the IL stages and their evaluations are rebuilt, no others.
    changed = {**TINY, "il": {**TINY["il"], "steps": 5}}
    lines = []
    reproduce("table1", "goto-distractor", "demo", out, workers=2, overrides=changed, report=lines.append, **SPLIT)
    after = _stage_times(out)
    assert {k: v for k, v in after.items() if k in before} == before  # nothing reused was touched
    new = set(after) - set(before)
    kinds = {name.split("-")[0] for name in new}
    assert kinds == {"il", "finetune", "evaluate"}
    assert not any(n.startswith(("planner", "ivd", "data")) for n in new)


def test_stage_keys_follow_config_and_inputs():
    demo = get_preset("demo")
    builder = Builder("goto-distractor", demo)
    again = Builder("goto-distractor", demo)
    assert builder.ivd("wsad").key == again.ivd("wsad").key
    longer = Builder("goto-distractor", demo.with_overrides(ivd={**demo.ivd, "steps": 301}))
    assert longer.ivd("wsad").key != builder.ivd("wsad").key
    other_data = Builder("goto-distractor", demo.with_overrides(data="smoke"))
    assert other_data.ivd("wsad").key != builder.ivd("wsad").key  # an input changed


def _keys(**builder_args) -> dict[str, str]:
    """Keys of one stage of each kind (and of both kinds of evaluation), from the demo scale."""
    b = Builder("goto-distractor", builder_args.pop("preset", get_preset("demo")), **builder_args)
    planner, il = b.planner(0), b.il(0, "union")
    return {"data": b.data.key, "ivd": b.ivd("wsad").key, "planner": planner.key, "il": il.key,
            "finetune planner": b.finetune(planner, "planner", "wsad").key,
            "finetune il": b.finetune(il, "il", "wsad").key,
            "evaluate ucap": b.evaluate(planner, ["wsad"]).key, "evaluate il": b.evaluate(il, ["wsad"]).key}


def _changed(before: dict, after: dict) -> set[str]:
    return {name for name in before if before[name] != after[name]}


def test_stage_keys_hash_the_resolved_defaults(monkeypatch):
    """Editing a config default or a dataset size rebuilds the stages it reaches, and only those."""
    from ucap.data import presets as data_presets
    from ucap.train.ivd import IVDTrainConfig

    before = _keys()
    monkeypatch.setitem(IVDTrainConfig.__init__.__kwdefaults__, "lr", 3e-3)  # not set by the demo scale
    assert _changed(before, _keys()) == {"ivd", "evaluate ucap"}
    monkeypatch.undo()
    monkeypatch.setitem(TrainConfig.__init__.__kwdefaults__, "noise_mean", 0.5)
    assert _changed(before, _keys()) == {"planner", "finetune planner", "evaluate ucap"}
    monkeypatch.undo()
    sizes = data_presets.PRESETS["demo"]["goto-distractor"]
    monkeypatch.setitem(data_presets.PRESETS["demo"], "goto-distractor", replace(sizes, val=sizes.val + 1))
    assert _changed(before, _keys()) == set(before)  # every stage reads the datasets
    monkeypatch.undo()
    assert _keys() == before


def test_stage_keys_leave_out_where_and_how_verbosely_a_stage_runs():
    demo = get_preset("demo")
    keys = _keys(device="auto")
    assert _keys(device="cuda") == _keys(device="cpu") == keys
    quiet = demo.with_overrides(planner={**demo.planner, "log_every": 500}, ivd={**demo.ivd, "log_every": 7},
                                il={**demo.il, "log_every": 3}, inference=InferenceConfig(device="cuda:1"))
    assert _keys(preset=quiet) == keys
    louder = demo.with_overrides(planner={**demo.planner, "val_every": 250})  # which weights best.pt keeps
    assert _changed(keys, _keys(preset=louder)) == {"planner", "finetune planner", "evaluate ucap"}


@pytest.mark.parametrize("module,changed", [
    ("models/ivd.py", {"ivd", "evaluate ucap", "evaluate il"}),
    # finetuning imports both trainers and evaluation every loader: the import graph over-approximates, never misses
    ("models/il.py", {"il", "finetune il", "finetune planner", "evaluate ucap", "evaluate il"}),
    ("models/planner/unet.py", {"planner", "finetune planner", "finetune il", "evaluate ucap", "evaluate il"}),
    ("train/finetune.py", {"finetune planner", "finetune il"}),
    ("act/methods.py", {"evaluate ucap", "evaluate il"}),
    ("world/expert.py", {"data", "ivd", "planner", "il", "finetune planner", "finetune il", "evaluate ucap",
                         "evaluate il"}),
])
def test_stage_keys_follow_the_code_each_kind_runs(monkeypatch, module, changed):
    from ucap.experiments import stages

    before = _keys()
    digest = stages.source_digest
    monkeypatch.setattr(stages, "source_digest", lambda name: "edited" if name == module else digest(name))
    assert _changed(before, _keys()) == changed


def test_stage_keys_are_the_same_in_another_process(tmp_path):
    import os
    import subprocess
    import sys

    code = ("from ucap.experiments.graph import Builder; from ucap.experiments.presets import get_preset; "
            "b = Builder('goto-distractor', get_preset('demo'), device='cpu'); "
            "print(b.evaluate(b.planner(0), ['wsad', 'dir8']).key)")
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True,
                         env={**os.environ, "PYTHONHASHSEED": "12345"})
    assert out.returncode == 0, out.stderr
    b = Builder("goto-distractor", get_preset("demo"))
    assert out.stdout.strip() == b.evaluate(b.planner(0), ["wsad", "dir8"]).key


def test_a_stage_that_does_not_resolve_is_a_clear_error():
    from ucap.core.errors import UcapError

    with pytest.raises(UcapError, match="config of a planner stage does not resolve"):
        Stage("planner", {"steps": 1}).key
    with pytest.raises(UcapError, match="unknown stage kind"):
        Stage("bake", {}).key


def test_failed_stage_is_reported_and_not_marked_done(tmp_path):
    builder = Builder("goto-distractor", get_preset("demo").with_overrides(**TINY), device="cpu")
    model = builder.il(0, "union")
    builder.data.path(tmp_path).mkdir(parents=True)  # a "finished" data stage without its datasets
    (builder.data.path(tmp_path) / "stage.json").write_text(json.dumps({"result": {}}))
    with pytest.raises(Exception, match="failed"):
        run_pipeline([model], tmp_path, LocalExecutor(1), report=lambda _: None)
    assert not model.done(tmp_path)


_ORPHAN = """
import os, sys, time
from ucap.experiments.executor import LocalExecutor
executor = LocalExecutor(1)
worker = executor.pool.submit(os.getpid).result()
executor.pool.submit(time.sleep, 120)  # a long task, and not a stage: it does not unwind on SIGTERM
time.sleep(1)  # the worker is in it
print(worker, flush=True)
time.sleep(120)
"""


def _gone(pid: int, within: float = 30.0) -> bool:
    import os
    import time

    deadline = time.monotonic() + within
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        try:  # a zombie has ended (it runs nothing and holds no lock): only its reaper, maybe not init here, is late
            if open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0] == "Z":
                return True
        except (OSError, IndexError):
            pass
        try:  # reap it when it is this process's child
            os.waitpid(pid, os.WNOHANG)
        except ChildProcessError:
            pass
        time.sleep(0.2)
    return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the kernel's parent-death signal is Linux's")
def test_workers_die_with_a_killed_pipeline():
    """kill -9 of `ucap reproduce` leaves no worker training on, holding its stage's lock: not even one running
    code that does not unwind on SIGTERM (it is ended outright, UNWIND_SECONDS later)."""
    parent = subprocess.Popen([sys.executable, "-c", _ORPHAN], stdout=subprocess.PIPE, text=True)
    worker = int(parent.stdout.readline())
    parent.kill()
    parent.wait()
    assert _gone(worker)


def test_closing_the_executor_stops_a_running_stage():
    """Ctrl-C (or an error of the pipeline itself) ends it at once: close() does not wait for the running stages."""
    import time

    executor = LocalExecutor(1)
    worker = executor.pool.submit(__import__("os").getpid).result()
    stage = executor.pool.submit(time.sleep, 120)
    while not stage.running():
        time.sleep(0.05)
    executor.close()
    assert _gone(worker)
    assert stage.exception() is not None  # stopped (the pool reports it broken), not waited for


class _Recording:
    """An executor that records submission order and marks stages done without running them."""

    def __init__(self, root):
        self.root, self.submitted = root, []

    def submit(self, stage, root):
        self.submitted.append(stage.kind)
        stage.path(root).mkdir(parents=True, exist_ok=True)  # a half-done stage's folder may be there
        (stage.path(root) / "stage.json").write_text(json.dumps({"result": {}}))
        return stage

    def wait_any(self, futures):
        return futures[:1]

    def outcome(self, future):
        return None

    def close(self):
        pass


def test_ready_stages_are_submitted_longest_first(tmp_path):
    builder = Builder("goto-distractor", get_preset("demo"))
    il = builder.il(0, "union")
    stages = [builder.evaluate(il, ["wsad"]), il, builder.planner(0), builder.evaluate(il, ["dir8"])]
    executor = _Recording(tmp_path)
    run_pipeline(stages, tmp_path, executor, report=lambda _: None)
    assert executor.submitted == ["data", "planner", "il", "evaluate", "evaluate"]
    assert all(s.done(tmp_path) for s in stages)


class _FailingIL(_Recording):
    """A recording executor whose IL runs fail."""

    def outcome(self, future):
        if future.kind == "il":
            (future.path(self.root) / "stage.json").unlink()
            raise RuntimeError("the IL run diverged")


def test_a_failed_stage_drops_the_stages_that_need_it_and_the_others_go_on(tmp_path):
    """One bad stage of a long pipeline does not stop the independent ones (a maze run once lost two running
    trainings that way): its evaluation is dropped, the planner and its evaluation still run, and the run ends
    with an error that names the failed stage."""
    builder = Builder("goto-distractor", get_preset("demo"))
    il, planner = builder.il(0, "union"), builder.planner(0)
    stages = [builder.evaluate(il, ["wsad"]), builder.evaluate(planner, ["wsad"])]
    executor, lines = _FailingIL(tmp_path), []
    with pytest.raises(UcapError, match=r"stage .* failed: the IL run diverged \(its directory: .*il-.*1 stages that"):
        run_pipeline(stages, tmp_path, executor, report=lines.append)
    assert executor.submitted.count("il") == 1 and executor.submitted.count("evaluate") == 1  # the planner's
    assert not stages[0].done(tmp_path) and stages[1].done(tmp_path) and not il.done(tmp_path)
    assert any(line.startswith("  FAILED") and "1 stages that need it dropped" in line for line in lines)


class _OneAtATime(_Recording):
    """A recording executor with one worker: it is handed one stage at a time, and holds it until asked."""

    capacity = 1

    def submit(self, stage, root):
        assert not getattr(self, "running", None), "a second stage was handed out while one was running"
        self.running = super().submit(stage, root)
        return self.running

    def wait_any(self, futures):
        self.running = None
        return futures[:1]


def test_a_limited_executor_gets_the_most_urgent_ready_stage_each_time_one_ends(tmp_path):
    """With as many stages handed out as it has workers, the next one is chosen when one ends: a view of the data
    that became ready later still goes before the IL run that was ready long before (its models wait for it)."""
    builder = Builder("goto-distractor", get_preset("demo"))
    scarce = builder.scarce(10)
    stages = [builder.il(0, "union"), builder.planner(0), scarce.il(0, "union"), builder.evaluate(builder.il(0, "union"),
                                                                                                ["wsad"])]
    executor = _OneAtATime(tmp_path)
    run_pipeline(stages, tmp_path, executor, report=lambda _: None)
    assert executor.submitted == ["data", "planner", *["fewshot-data"] * 6, "subset", "il", "il", "evaluate"]


def test_earlier_phases_finish_before_later_ones_start(tmp_path):
    """With phases, the IL row (phase 0) is trained and evaluated before the planner (phase 1) starts, though the
    planner is the longer stage; without them, longest first."""
    builder = Builder("goto-distractor", get_preset("demo"))
    il = builder.il(0, "union")
    first, second = [builder.evaluate(il, ["wsad"])], [builder.planner(0)]
    executor = _OneAtATime(tmp_path / "phased")
    seen = []  # what had been handed out when each phase was said to be done
    run_pipeline(first + second, tmp_path / "phased", executor, report=lambda _: None, phases=[first, second],
                 on_phase=lambda i: seen.append((i, list(executor.submitted))))
    assert executor.submitted == ["data", "il", "evaluate", "planner"]
    assert seen == [(0, ["data", "il", "evaluate"]), (1, ["data", "il", "evaluate", "planner"])]
    seen.clear()
    run_pipeline(first + second, tmp_path / "phased", _OneAtATime(tmp_path / "phased"), report=lambda _: None,
                 phases=[first, second], on_phase=lambda i: seen.append((i, [])))
    assert seen == [(0, []), (1, [])]  # done before anything ran: said at the start
    executor = _OneAtATime(tmp_path / "flat")
    run_pipeline(first + second, tmp_path / "flat", executor, report=lambda _: None)
    assert executor.submitted == ["data", "planner", "il", "evaluate"]


def test_records_carry_a_run_and_are_rebuilt_only_where_a_stage_that_runs_reads_them(tmp_path):
    """A run exported as records and imported elsewhere is done (nothing runs, its results read back); a new
    evaluation of its IL model rebuilds the data and the model it reads, and leaves the old evaluation a record."""
    from ucap.experiments.stages import export_records, import_records

    builder = Builder("goto-distractor", get_preset("demo"))
    il = builder.il(0, "union")
    old, new = builder.evaluate(il, ["wsad"]), builder.evaluate(il, ["dir8"])
    first = tmp_path / "first"
    run_pipeline([old], first, _Recording(first), report=lambda _: None)
    (il.path(first) / "model.pt").write_bytes(b"weights")
    assert export_records(first, tmp_path / "records") == 3
    assert not (il.path(tmp_path / "records") / "model.pt").exists()  # the record alone, not the model
    second = tmp_path / "second"
    assert import_records(tmp_path / "records", second) == 3
    executor = _Recording(second)
    results = run_pipeline([old], second, executor, report=lambda _: None)
    assert executor.submitted == [] and results[old.key] == {}
    assert old.record_only(second) and il.record_only(second)
    executor = _Recording(second)
    run_pipeline([old, new], second, executor, report=lambda _: None)
    assert executor.submitted == ["data", "il", "evaluate"]
    assert not il.record_only(second) and old.record_only(second) and new.done(second)
    assert import_records(tmp_path / "records", second) == 0  # finished stages are never replaced


def test_an_imported_record_replaces_a_half_done_stage(tmp_path):
    from ucap.experiments.stages import RECORD_ONLY, claim_results_dir, import_records

    builder = Builder("goto-distractor", get_preset("demo"))
    records, run = tmp_path / "records", tmp_path / "run"
    (builder.data.path(records)).mkdir(parents=True)
    (builder.data.path(records) / "stage.json").write_text(json.dumps({"result": {"episodes": 1}}))
    claim_results_dir(run)  # as `ucap reproduce` marks its --out before its first stage
    builder.data.path(run).mkdir(parents=True)
    (builder.data.path(run) / "partial.zarr").write_text("half")
    assert import_records(records, run) == 1
    assert builder.data.result(run) == {"episodes": 1} and (builder.data.path(run) / RECORD_ONLY).exists()
    assert not (builder.data.path(run) / "partial.zarr").exists()


def test_cache_commands_say_what_is_wrong_in_one_line(tmp_path):
    for args in (["export", str(tmp_path), str(tmp_path / "dest")], ["import", str(tmp_path), str(tmp_path / "run")]):
        done = subprocess.run([sys.executable, "-m", "ucap.cli", "cache", *args], capture_output=True, text=True)
        assert done.returncode == 1 and done.stderr.count("\n") == 1 and "stage" in done.stderr, done.stderr


def test_ray_executor_runs_stages_on_a_local_runtime(table1, tmp_path, fresh_registry):
    """Ray's workers learn what crab is, and train the very IVDs the local executor trained for Table 1."""
    pytest.importorskip("ray")
    import shutil

    from ucap.experiments.executor import RayExecutor
    out = table1[0]
    builder = Builder("goto-distractor", get_preset("demo").with_overrides(**TINY), **SPLIT)
    stages = [builder.ivd("crab"), builder.ivd("left_right")]
    shutil.copytree(builder.data.path(out), builder.data.path(tmp_path))  # the data, not the IVDs
    results = run_pipeline(stages, tmp_path, RayExecutor("local"), report=lambda _: None)
    assert all(s.done(tmp_path) for s in stages)
    local = {s.key: json.loads((s.path(out) / "stage.json").read_text())["result"] for s in stages}
    assert {k: results[k]["val_accuracy"] for k in local} == {k: r["val_accuracy"] for k, r in local.items()}


def test_local_workers_each_get_their_own_gpu(monkeypatch):
    """Worker k sees GPU k mod count (tested with a fake GPU count: no GPU here)."""
    import multiprocessing
    import os

    import torch

    from ucap.experiments import executor

    monkeypatch.delenv("CUDA_VISIBLE_DEVICES", raising=False)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 3)
    assert executor.visible_gpus() == ["0", "1", "2"]
    assert [executor.gpu_of_worker(k, ["0", "1", "2"]) for k in range(5)] == ["0", "1", "2", "0", "1"]
    assert executor.gpu_of_worker(1, ["0"]) is None  # one GPU: every worker shares it, nothing to set
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "4,6")  # GPUs already narrowed by the user: hand those out
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    assert executor.visible_gpus() == ["4", "6"]
    counter, seen = multiprocessing.Value("i", 0), []
    for _ in range(3):
        executor._take_gpu(counter, ["4", "6"])
        seen.append(os.environ["CUDA_VISIBLE_DEVICES"])
    assert seen == ["4", "6", "4"]
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "4,6")
    assert executor.LocalExecutor(1).gpus == []  # a single worker keeps every GPU (cuda:N still works)
    pool = executor.LocalExecutor(2)  # real workers, given the (fake) GPUs by the parent
    try:
        assert pool.gpus == ["4", "6"]
        got = {pool.pool.submit(os.getenv, "CUDA_VISIBLE_DEVICES").result() for _ in range(4)}
    finally:
        pool.close()
    assert got and got <= {"4", "6"}


class _FakeRay:
    """Records the GPUs each task asks for; a cluster with ``gpus`` GPUs."""

    def __init__(self, gpus: int):
        self.gpus, self.asked = gpus, []

    def is_initialized(self):
        return True

    def cluster_resources(self):
        return {"CPU": 8.0, **({"GPU": float(self.gpus)} if self.gpus else {})}

    def remote(self, **resources):
        ray = self

        class Task:
            def options(self, num_gpus):
                ray.asked.append(num_gpus)
                return self

            def remote(self, *args):
                return args

        return lambda function: Task()


@pytest.mark.parametrize("device,cluster_gpus,asked", [
    ("cuda", 2, [0, 1, 1]), ("auto", 2, [0, 1, 1]), ("auto", 0, [0, 0, 0]), ("cpu", 2, [0, 0, 0])])
def test_ray_tasks_ask_for_a_gpu_when_their_stage_runs_on_cuda(monkeypatch, tmp_path, device, cluster_gpus, asked):
    import sys

    from ucap.experiments.executor import RayExecutor

    ray = _FakeRay(cluster_gpus)
    monkeypatch.setitem(sys.modules, "ray", ray)
    builder = Builder("goto-distractor", get_preset("demo"), device=device)
    executor = RayExecutor("auto")
    for stage in (builder.data, builder.planner(0), builder.evaluate(builder.il(0, "sa", agent="wsad"), ["wsad"])):
        executor.submit(stage, tmp_path)
    assert ray.asked == asked  # data stages never take a GPU


def test_ray_refuses_cuda_on_a_cluster_without_gpus(monkeypatch, tmp_path):
    import sys

    from ucap.core.errors import UcapError
    from ucap.experiments.executor import RayExecutor

    monkeypatch.setitem(sys.modules, "ray", _FakeRay(0))
    builder = Builder("goto-distractor", get_preset("demo"), device="cuda")
    with pytest.raises(UcapError, match="has no GPU"):
        RayExecutor("auto").submit(builder.ivd("wsad"), tmp_path)


def test_a_level_of_a_preset_runs_with_its_own_planner_warm_started_from_another_level(tmp_path):
    """A preset's per-level changes (the maze: route learning, planners warm-started from the 8x8 ones): the
    maze planner reads the 8x8 planner of the same recipe, itself a stage on the 8x8 level's data."""
    maze = {"warm_start": "goto-distractor", "episodes": 2, "planner": {"route": "input", "window": 9, "steps": 4}}
    preset = replace(get_preset("demo").with_overrides(**TINY), levels={"goto-distractor-large": maze})
    assert preset.for_level("goto-distractor") == replace(preset, levels={})  # other levels are unchanged
    builder = Builder("goto-distractor-large", preset.for_level("goto-distractor-large"), train_agents="standard",
                      heldout_agents="left_right")  # one agent of each: the least data that has every dataset
    assert builder.preset.episodes == 2 and builder.preset.planner["batch_size"] == 8  # merged into the preset's
    planner = builder.planner(0, conditioning="agent-id")
    source = planner.inputs["warm_start"]
    assert (source.config["level"], source.config["train"]["conditioning"]) == ("goto-distractor", "agent-id")
    assert "route" not in source.config["train"] and source.config["train"]["steps"] == 6
    assert source.inputs["data"].config["level"] == "goto-distractor"
    assert builder.planner(1).inputs["warm_start"].config["train"]["seed"] == 1
    run_pipeline([planner], tmp_path, LocalExecutor(1), report=lambda _: None)
    saved = torch.load(planner.path(tmp_path) / "best.pt", weights_only=False)
    train = json.loads(saved["train_config"])
    assert train["warm_start"] == str(source.path(tmp_path)) and train["route"] == "input"
    planner_config = json.loads(saved["planner_config"])
    assert planner_config["grid"] == [19, 19] and planner_config["window"] == 9
    with pytest.raises(UcapError, match="its own level"):
        replace(preset, levels={"goto": {"warm_start": "goto"}}).for_level("goto")


def test_the_quick_maze_warm_starts_from_the_8x8_table1_planners():
    """The maze's planners start from the very stages the 8x8 pipelines train (shared in one --out)."""
    quick = get_preset("quick")
    maze, eight = (Builder(level, quick.for_level(level)) for level in ("goto-distractor-large", "goto-distractor"))
    for conditioning in ("action-space", "agent-id"):
        assert maze.planner(1, conditioning=conditioning).inputs["warm_start"].key == eight.planner(
            1, conditioning=conditioning).key
    assert maze.planner(0).config["train"]["route"] == "input" and "warm_start" not in eight.planner(0).inputs
    assert (maze.planner(0).config["train"]["window"], eight.planner(0).config["train"].get("window", 0)) == (9, 0)
    assert (maze.il(0, "union").config["train"]["steps"], maze.preset.episodes) == (8000, 128)


class _FailsOn(_Recording):
    """A recording executor whose stage of one kind fails (an interrupted run)."""

    def __init__(self, root, kind):
        super().__init__(root)
        self.kind = kind

    def submit(self, stage, root):
        if stage.kind != self.kind:
            return super().submit(stage, root)
        self.submitted.append(stage.kind)
        stage.path(root).mkdir(parents=True)  # started, never finished
        return stage

    def outcome(self, future):
        if future.kind == self.kind:
            raise RuntimeError("interrupted")


def test_an_interrupted_rebuild_leaves_the_records_of_stages_not_yet_handed_out(tmp_path):
    """Records are dropped only when their stage is handed out: a run that stops while rebuilding the data keeps
    the IL model's record (which a pipeline's writer may still read), and the next run rebuilds both."""
    from ucap.experiments.stages import export_records, import_records

    builder = Builder("goto-distractor", get_preset("demo"))
    il = builder.il(0, "union")
    old, new = builder.evaluate(il, ["wsad"]), builder.evaluate(il, ["dir8"])
    first, second = tmp_path / "first", tmp_path / "second"
    run_pipeline([old], first, _Recording(first), report=lambda _: None)
    export_records(first, tmp_path / "records")
    import_records(tmp_path / "records", second)
    with pytest.raises(UcapError, match="interrupted"):
        run_pipeline([new], second, _FailsOn(second, "data"), report=lambda _: None)
    assert il.record_only(second) and il.result(second) == {}  # not handed out: its record stays
    executor = _Recording(second)
    run_pipeline([new], second, executor, report=lambda _: None)
    assert executor.submitted == ["data", "il", "evaluate"] and il.done(second) and not il.record_only(second)
