"""``ucap reproduce fewshot``: the few-shot curve end to end at a tiny size, its data, its reuse of Table 1."""

import csv
import json
import subprocess
import sys

import numpy as np
import pytest
from test_reproduce import SPLIT, TINY, _stage_times

from ucap.core.embodiments import get_embodiment
from ucap.core.errors import UcapError
from ucap.data.presets import dataset_path
from ucap.data.store import open_dataset
from ucap.experiments.fewshot import (
    METHODS,
    fewshot_stages,
    new_agent_share,
    summarize,
    training_episodes,
    write_fewshot,
)
from ucap.experiments.graph import OOD_AGENTS, Builder
from ucap.experiments.presets import get_preset
from ucap.experiments.reproduce import reproduce
from ucap.experiments.stages import closure
from ucap.experiments.table1 import table1_stages
from ucap.train.finetune import REPLAY_FRACTION

#: N = 2 leaves one episode to train on: every finetuning batch then has less of the new agent's windows than
#: the library's share (the adapted share); 12 fits in the smoke data's 40 training episodes (the prefix check).
GRID = (2, 12)
FEWSHOT = {**TINY, "fewshot_grid": GRID}


#: Held out in :data:`SPLIT` (the paper's split has two: every claim here holds per agent).
HELDOUT = ["left_right"]


def _builder():
    return Builder("goto-distractor", get_preset("demo").with_overrides(**FEWSHOT),
                   train_agents=SPLIT["train_agents"], heldout_agents=SPLIT["heldout_agents"])


@pytest.fixture(scope="module")
def fewshot(tmp_path_factory):
    out = tmp_path_factory.mktemp("fewshot")
    lines = []
    paths = reproduce("fewshot", "goto-distractor", "demo", out, workers=2, overrides=FEWSHOT, report=lines.append,
                      **SPLIT)
    return out, paths, lines


def test_fewshot_writes_every_method_at_every_n(fewshot):
    out, paths, _ = fewshot
    assert [p.name for p in paths] == ["fewshot.md", "fewshot.csv", "fewshot-ivd.csv", "fewshot.png"]
    assert all(p.stat().st_size > 0 for p in paths)
    rows = list(csv.DictReader(open(out / "fewshot.csv")))
    assert [(r["method"], int(r["episodes"])) for r in rows] == [(m, n) for m in METHODS for n in GRID]
    for r in rows:
        assert r["seeds"] == "1" and r["success_se"] == ""  # one seed: no standard error
        values = [float(r[k]) for k in ("success", *(f"success_{a}" for a in HELDOUT))]
        assert all(0.0 <= v <= 1.0 for v in values)
        assert float(r["success"]) == pytest.approx(np.mean(values[1:]))  # the mean over the held-out agents
        if r["method"] == METHODS[0]:  # nothing finetuned: the pooled planner and a new IVD
            assert r["finetune_steps"] == r["new_agent_share"] == ""
        else:  # Table 1's finetuning budget for every N; the library's share of each batch where it fills it
            assert int(r["finetune_steps"]) == TINY["finetune_steps"] and float(r["cpu_minutes"]) > 0
            share, full = float(r["new_agent_share"]), 1 - REPLAY_FRACTION["planner" if "UCAP" in r["method"] else "il"]
            assert share == full if r["episodes"] == "12" else 0 < share < full
    ivd = list(csv.DictReader(open(out / "fewshot-ivd.csv")))
    assert [int(r["episodes"]) for r in ivd] == list(GRID) and [r["heldout_episodes"] for r in ivd] == ["1", "1"]
    for r in ivd:
        assert all(0.0 <= float(r[k]) <= 1.0 for k in ("val_accuracy", "heldout_accuracy",
                                                       *(f"val_accuracy_{a}" for a in HELDOUT)))
        assert int(r["steps"]) == TINY["ivd"]["steps"]
    # the batch is the preset's unless the training episodes (N - 1 here, each >= 4 actions) hold fewer transitions
    assert [int(r["batch_size"]) for r in ivd] == [4, TINY["ivd"]["batch_size"]]
    md = (out / "fewshot.md").read_text()
    assert all(m in md for m in METHODS) and "N = 12" in md and "accuracy on `<agent>-val`" in md


def test_fewshot_data_is_the_first_n_episodes_of_the_agents_stream(fewshot):
    out, _, _ = fewshot
    builder = _builder()
    for agent in builder.heldout_agents:
        whole = open_dataset(dataset_path(builder.data.path(out), "goto-distractor", f"{agent}-train"))
        for n in GRID:
            stage = fewshot_stages(builder, 1)["ivd"][n][0][builder.heldout_agents.index(agent)].inputs["episodes"]
            assert stage.done(out) and stage.result(out) == {"episodes": n}
            first = open_dataset(dataset_path(stage.path(out), "goto-distractor", f"{agent}-first{n}"))
            assert first.num_episodes == n and set(first.agents.tolist()) == {get_embodiment(agent).id}
            assert first.attrs["split"] == "train"
            assert np.array_equal(first.seeds, whole.seeds[:n])  # the same layouts, in the same order
            assert np.array_equal(first.start_hashes, whole.start_hashes[:n])
            assert np.array_equal(first.lengths, whole.lengths[:n])
            assert np.array_equal(first.episode(n - 1)["actions"], whole.episode(n - 1)["actions"])


def test_fewshot_trains_on_the_n_episodes_only(fewshot):
    """The IVD validates on its own held-out episodes (no val_data), the finetuning runs read a mix of the N
    episodes and the pooled data (which has no episode of a held-out agent)."""
    out, _, _ = fewshot
    builder = _builder()
    plan = fewshot_stages(builder, 1)
    for n in GRID:
        for ivd in plan["ivd"][n][0]:
            config = json.loads((ivd.path(out) / "config.json").read_text())
            first = open_dataset(dataset_path(ivd.inputs["episodes"].path(out), "goto-distractor",
                                              f"{ivd.config['agent']}-first{n}"))
            assert config["train"]["val_data"] is None and config["data_hash"] == first.content_hash
        for method in METHODS[1:]:
            for evaluation in plan["success"][method][n][0]:
                tuned = evaluation.inputs["model"]
                agent, mix = tuned.config["agent"], open_dataset(tuned.path(out) / "run-replay.zarr")
                sources = [s.path.name for s in mix.sources]  # pooled-train, a mix itself, by its sources
                assert sources == [f"{agent}-first{n}.zarr", *(f"{a}-train.zarr" for a in builder.train_agents)]
                assert (mix.agents == get_embodiment(agent).id).sum() == n


def test_fewshot_reuses_table1s_pooled_stages(fewshot):
    """The same keys as Table 1's data, planner and IL stages: one --out serves both pipelines. UCAP with a
    new IVD only evaluates Table 1's planner itself, with the few-shot IVDs in place of Table 1's."""
    out, _, _ = fewshot
    builder = _builder()
    plan = fewshot_stages(builder, 1)
    table1 = {s.key: s for s in closure([s for runs in table1_stages(builder, 1).values() for run in runs
                                         for part in run.values() for s in part])}
    pooled = [builder.data, builder.planner(0), builder.il(0, "union"), builder.il(0, "heads")]
    assert all(s.key in table1 and s.done(out) for s in pooled)
    for n in GRID:
        (evaluation,) = plan["success"][METHODS[0]][n][0]
        assert evaluation.inputs["model"].key == builder.planner(0).key
        ivds = {name: s for name, s in evaluation.inputs.items() if name.startswith("ivd:")}
        assert sorted(ivds) == [f"ivd:{a}" for a in sorted(builder.heldout_agents)]
        assert {s.kind for s in ivds.values()} == {"fewshot-ivd"} and {s.config["episodes"] for s in ivds.values()} == {n}
        assert json.loads((evaluation.path(out) / "stage.json").read_text())["result"].keys() == set(HELDOUT)
        sources = {m: {e.inputs["model"].inputs["model"].key for e in plan["success"][m][n][0]} for m in METHODS[1:]}
        assert sources == {METHODS[1]: {builder.planner(0).key}, METHODS[2]: {builder.il(0, "union").key},
                           METHODS[3]: {builder.il(0, "heads").key}}
    kinds = {p.name.rsplit("-", 1)[0] for p in (out / "stages").iterdir()}
    assert kinds == {"data", "planner", "il", "dynamics", "fewshot-data", "fewshot-ivd", "fewshot-finetune", "evaluate"}


def test_a_second_fewshot_run_is_all_cached(fewshot):
    out, _, _ = fewshot
    before = _stage_times(out)
    lines = []
    reproduce("fewshot", "goto-distractor", "demo", out, workers=2, overrides=FEWSHOT, report=lines.append, **SPLIT)
    assert "0 to run" in lines[0] and _stage_times(out) == before


def _finish(stage, root, result):
    """Mark ``stage`` done with ``result`` (what a job would have returned)."""
    stage.path(root).mkdir(parents=True, exist_ok=True)
    (stage.path(root) / "stage.json").write_text(json.dumps({"result": result}))


def test_several_seeds_give_means_and_standard_errors(tmp_path):
    """Each cell: the mean over held-out agents per seed, then mean and standard error over seeds (results
    made up here: 2 seeds, 0.1 apart, so every standard error is 0.05)."""
    builder = Builder("goto-distractor", get_preset("demo").with_overrides(fewshot_grid=(10, 100)))
    plan = fewshot_stages(builder, 2)
    for k, method in enumerate(METHODS):
        for n, runs in plan["success"][method].items():
            for seed, run in enumerate(runs):
                for evaluation in run:
                    _finish(evaluation, tmp_path, {a: 0.1 * seed + 0.01 * k + 0.002 * OOD_AGENTS.index(a)
                                                   + n / 1e4 for a in evaluation.config["agents"]})
                    if method != METHODS[0]:
                        _finish(evaluation.inputs["model"], tmp_path, {"cpu_minutes": 1.5})
    for n, runs in plan["ivd"].items():
        for seed, run in enumerate(runs):
            for ivd in run:
                _finish(ivd, tmp_path, {"val_accuracy": 0.5 + 0.1 * seed, "heldout_accuracy": 0.6 + 0.1 * seed,
                                        "steps": 300, "cpu_minutes": 0.1})
    rows, ivd_rows = summarize(plan, tmp_path)
    assert [(r["method"], r["episodes"]) for r in rows] == [(m, n) for m in METHODS for n in (10, 100)]
    for k, r in enumerate(rows):
        assert r["seeds"] == 2 and r["success_se"] == pytest.approx(0.05)
        assert r["success"] == pytest.approx(0.05 + 0.01 * (k // 2) + 0.001 + r["episodes"] / 1e4)
        assert r["success_all_diagonal"] - r["success_left_right"] == pytest.approx(0.002)
    assert [r.get("new_agent_share") for r in rows if r["episodes"] == 10] == [None, 9 / 64, 36 / 128, 36 / 128]
    assert all(r["val_accuracy"] == pytest.approx(0.55) and r["val_accuracy_se"] == pytest.approx(0.05)
               and r["heldout_accuracy"] == pytest.approx(0.65) for r in ivd_rows)
    paths = write_fewshot(rows, ivd_rows, tmp_path, "made-up results")
    assert "0.050" in paths[0].read_text() and paths[3].stat().st_size > 0


def test_the_new_agents_share_of_a_finetuning_batch():
    """As the library's finetuning (a planner's quarter, an IL policy's half), unless the N episodes' training
    windows cannot fill it; then at most
    what they hold once the finetuning loader rounds it to windows."""
    builder = Builder("goto-distractor", get_preset("quick"))
    planner, union = builder.planner(0), builder.il(0, "union")  # batches of 64 windows, 256 transitions
    assert new_agent_share(planner, 5000) == 0.25 and new_agent_share(union, 100) == 0.5
    assert new_agent_share(planner, 10) == 9 / 64 and new_agent_share(union, 10) == 4 * 9 / 256
    for n in range(2, 40):
        for model, batch, per_episode in ((planner, 64, 1), (union, 256, 4)):
            share = new_agent_share(model, n)
            windows = min(batch - 1, max(1, round(batch * (1 - (1 - share)))))  # ucap.data.windows.FocusLoader
            assert windows <= per_episode * training_episodes(n)


def test_a_grid_without_an_episode_to_train_on_is_refused(tmp_path):
    with pytest.raises(UcapError, match="N >= 2"):
        reproduce("fewshot", "goto-distractor", "demo", tmp_path, overrides={**FEWSHOT, "fewshot_grid": (1, 10)})
    assert not (tmp_path / "stages").exists()  # refused before any stage


def test_reproduce_help_explains_fewshot():
    out = subprocess.run([sys.executable, "-m", "ucap.cli", "reproduce", "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "fewshot" in out.stdout and "IL-CA-AH" in out.stdout
