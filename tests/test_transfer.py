"""``ucap reproduce transfer``: every model trains on each agent's first N episodes alone, and the full size is
Table 1's and Figure 1's own stages."""

import csv
import json

import numpy as np
import pytest

from conftest import run_main
from test_reproduce import TINY
from ucap.core.errors import UcapError
from ucap.data.store import open_dataset
from ucap.experiments.figure1 import BARS, figure1_bars, figure1_grid, figure1_stages, figure1_targets
from ucap.experiments.graph import SCARCE_PLANNER, Builder
from ucap.experiments.presets import SHORTFALL, get_preset
from ucap.experiments.reproduce import reproduce
from ucap.experiments.stages import closure
from ucap.experiments.table1 import table1_stages
from ucap.experiments.transfer import (
    METHODS,
    VALIDATED,
    pooling_verdicts,
    sampling_se,
    sample_efficiency,
    shortfall,
    transfer_stages,
)

LEVEL = "goto-distractor"
#: Two training agents and one held out; built-in ones, since Figure 1 conditions a planner on agent ids.
SPLIT = {"train_agents": "standard,wsad", "heldout_agents": "left_right"}
N = 5  # the smoke data has 40 episodes per agent: N = 5 cuts every batch of TINY but the IL policies'
SCALE = {**TINY, "transfer_grid": (N,), "figure1_grid": (N,)}


def _builder(grid=(N,)):
    preset = get_preset("demo").for_level(LEVEL).with_overrides(**{**TINY, "transfer_grid": grid, "figure1_grid": grid})
    return Builder(LEVEL, preset, train_agents=SPLIT["train_agents"], heldout_agents=SPLIT["heldout_agents"])


@pytest.fixture(scope="module")
def transfer(tmp_path_factory):
    out = tmp_path_factory.mktemp("transfer")
    paths = reproduce(["transfer", "figure1"], LEVEL, "demo", out, workers=2, overrides=SCALE, report=lambda *_: None,
                      **SPLIT)
    return out, paths


def test_transfer_writes_every_method_at_every_n(transfer):
    out, paths = transfer
    assert [p.name for p in paths] == ["transfer.md", "transfer.csv", "transfer.png", "figure1.png", "figure1.csv"]
    rows = list(csv.DictReader(open(out / "transfer.csv")))
    assert [(r["method"], r["episodes_per_agent"]) for r in rows] == [(m, str(N)) for m in [*METHODS, *VALIDATED]]
    agents = ["standard", "wsad"]
    for r in rows:
        assert r["knowledge"] == METHODS[VALIDATED.get(r["method"], r["method"])]
        assert float(r["success"]) == pytest.approx(np.mean([float(r[a]) for a in agents]))
        assert float(r["cpu_minutes"]) > 0 and float(r["samples"]) > 0 and float(r["steps"]) > 0
    md = (out / "transfer.md").read_text()
    assert all(m in md for m in METHODS) and f"N = {N}: IL:" in md and "N to reach 0.99" in md
    assert f"furthest below the pooled planner on validation layouts at N = {N}." in md
    by_agent = md.split("Per agent")[1]
    assert f"| N = {N} | standard | wsad | mean |" in by_agent and all(f"| {m} | " in by_agent for m in METHODS)
    reports = [json.loads((p / "report.json").read_text()) for p in (out / "stages").glob("evaluate-*")]
    assert {r["config"]["split"] for r in reports} == {"test", "val"}  # the validated rows, on validation layouts


def test_every_model_trains_on_the_first_n_episodes_of_each_agent(transfer):
    out, _ = transfer
    builder = _builder()
    stages = closure([s for rows in transfer_stages(builder, 1).values() for runs in rows.values() for run in runs
                      for s in run])
    data = next(s for s in stages if s.kind == "data").path(out) / LEVEL
    view = next(s for s in stages if s.kind == "subset").path(out) / LEVEL
    models = [s for s in stages if s.kind in ("planner", "il", "ivd", "dynamics")]
    assert {s.kind for s in models} == {"planner", "il", "ivd", "dynamics"}
    for model in models:  # each reads its training data from the view, never the data stage's full sets
        assert model.inputs["data"].kind == "subset"
    for agent in ("standard", "wsad"):
        own, full = open_dataset(view / f"{agent}-train.zarr"), open_dataset(data / f"{agent}-train.zarr")
        assert own.num_episodes == N and full.num_episodes == 40
        for i in range(N):  # the first N episodes of the agent's training stream
            assert np.array_equal(own.episode(i)["frames"], full.episode(i)["frames"])
        val = open_dataset(view / f"{agent}-val.zarr")  # validation is the data stage's, whatever N
        assert [s.attrs["content_hash"] for s in val.sources] == [
            open_dataset(data / f"{agent}-val.zarr").attrs["content_hash"]]
    pooled = open_dataset(view / "pooled-train.zarr")
    assert pooled.num_episodes == 2 * N and sorted(pooled.attrs["agent_counts"].values()) == [N, N]
    assert not (view / "standard-large.zarr").exists()  # nothing bigger than N per agent to train on by mistake


def test_scarce_models_cut_their_batch_and_stop_at_a_plateau(transfer):
    out, _ = transfer
    stages = closure([s for rows in transfer_stages(_builder(), 1).values() for runs in rows.values()
                      for run in runs for s in run])
    trained = {(s.kind, s.config.get("dataset"), s.config.get("agent")): json.loads(
        (s.path(out) / "stage.json").read_text())["config"]["train"] for s in stages if s.kind in ("planner", "il", "ivd")}
    single, pooled = trained[("planner", "standard-train", None)], trained[("planner", "pooled-train", None)]
    assert single["batch_size"] == N and pooled["batch_size"] == TINY["planner"]["batch_size"]  # 2N >= 8
    assert all(single[k] == v and pooled[k] == v for k, v in SCARCE_PLANNER.items())
    assert trained[("ivd", None, "standard")]["batch_size"] == 4 * N  # an episode has at least 4 actions
    assert all(t["batch_size"] == TINY["il"]["batch_size"] for (kind, *_), t in trained.items() if kind == "il")


def test_a_rerun_reads_every_stage_from_the_cache(transfer):
    out, _ = transfer
    before = (out / "transfer.csv").read_text()
    lines = []
    reproduce("transfer", LEVEL, "demo", out, workers=1, overrides=SCALE, report=lines.append, **SPLIT)
    assert (out / "transfer.csv").read_text() == before
    assert not [line for line in lines if line.lstrip().startswith("done")]


def test_write_only_writes_the_finished_n_of_a_study_still_running_and_runs_nothing(transfer, tmp_path):
    """A study whose larger N are still to run: ``write_only`` writes the finished N's table, says which N are
    missing, and starts no stage; a pipeline with nothing finished writes nothing and says so."""
    out, _ = transfer
    stages = sorted(p.name for p in (out / "stages").iterdir())
    lines = []
    paths = reproduce(["transfer", "table1"], LEVEL, "demo", out, overrides={**SCALE, "transfer_grid": (N, 2 * N)},
                      write_only=True, report=lines.append, **SPLIT)
    assert [p.name for p in paths] == ["transfer.md", "transfer.csv", "transfer.png"]
    assert sorted(p.name for p in (out / "stages").iterdir()) == stages
    md = (out / "transfer.md").read_text()
    assert f"**Partial results.** The run has not finished N = {2 * N}" in md and f"| N = {N} |" in md
    assert f"N = {2 * N} |" not in md
    rows = list(csv.DictReader(open(out / "transfer.csv")))
    assert {r["episodes_per_agent"] for r in rows} == {str(N)}
    assert any(line.startswith("table1: ") and "nothing written" in line for line in lines)
    reproduce("transfer", LEVEL, "demo", out, overrides=SCALE, write_only=True, report=lines.append, **SPLIT)
    assert "Partial" not in (out / "transfer.md").read_text()  # the whole grid done again
    lines = []
    assert reproduce("transfer", LEVEL, "demo", out, overrides={**SCALE, "transfer_grid": (2 * N,)}, write_only=True,
                     report=lines.append, **SPLIT) == []  # no N finished: nothing to write, and a line says so
    assert any(line.startswith("transfer: none of its N is finished yet") for line in lines)
    assert sorted(p.name for p in (out / "stages").iterdir()) == stages


def test_transfer_n_replaces_the_grid_and_reuses_the_n_already_done(transfer):
    """``--transfer-n`` (an N added where a curve crosses 0.99, say) is the study's grid: the N already done keep
    their stages, the new one is what is left to run."""
    out, _ = transfer
    stages = sorted(p.name for p in (out / "stages").iterdir())
    reproduce("transfer", LEVEL, "demo", out, overrides=SCALE, transfer_n=(2 * N, N), write_only=True,
              report=lambda *_: None, **SPLIT)
    assert sorted(p.name for p in (out / "stages").iterdir()) == stages
    md = (out / "transfer.md").read_text()
    assert f"The run has not finished N = {2 * N}" in md and f"| N = {N} |" in md
    config = json.loads((out / "transfer-config.json").read_text())
    assert config["scale"]["transfer_grid"] == [N, 2 * N]
    reproduce("transfer", LEVEL, "demo", out, overrides=SCALE, write_only=True, report=lambda *_: None, **SPLIT)
    assert "Partial" not in (out / "transfer.md").read_text()


@pytest.mark.parametrize("grid", ["ten", "0,30", "30,,100"])
def test_transfer_n_refuses_what_is_not_a_grid_of_episodes(grid, tmp_path):
    result = run_main(["reproduce", "transfer", "--preset", "demo", "--out", tmp_path / "out", "--transfer-n", grid])
    assert result.returncode == 2 and "--transfer-n" in result.stderr
    assert not (tmp_path / "out").exists()


def test_figure1_is_drawn_where_the_transfer_study_finds_single_agent_planners_fall_short(transfer, tmp_path):
    """A ``shortfall`` entry of figure1_grid is the N the transfer study in --out picks on validation layouts;
    while those results are not done, Figure 1 is drawn without it and a line says why."""
    out, _ = transfer
    chosen = {**SCALE, "figure1_grid": (SHORTFALL,)}
    lines = []
    reproduce("figure1", LEVEL, "demo", out, overrides=chosen, report=lines.append, **SPLIT)
    assert any(f"on validation layouts at N = {N}: Figure 1 is drawn there too" in line for line in lines)
    assert not [line for line in lines if line.lstrip().startswith("done")]  # the transfer study's stages
    rows = list(csv.DictReader(open(out / "figure1.csv")))
    assert [r["planner"] for r in rows] == BARS and {r["episodes_per_agent"] for r in rows} == {str(N)}
    lines.clear()
    paths = reproduce("figure1", LEVEL, "demo", tmp_path / "new", overrides=chosen, write_only=True,
                      report=lines.append, **SPLIT)
    assert paths == [] and any("not all done in --out: drawn without it" in line for line in lines)


def test_figure1_write_only_draws_its_finished_panels_and_runs_nothing(transfer):
    """Figure 1 with a panel still to run (a larger N): ``write_only`` writes the finished panel alone and starts
    no stage; its panels are phases, the smaller N first."""
    from ucap.experiments.reproduce import _phases, _plan

    out, _ = transfer
    stages = sorted(p.name for p in (out / "stages").iterdir())
    paths = reproduce("figure1", LEVEL, "demo", out, overrides={**SCALE, "figure1_grid": (2 * N, N)}, write_only=True,
                      report=lambda *_: None, **SPLIT)
    assert [p.name for p in paths] == ["figure1.png", "figure1.csv"]
    assert sorted(p.name for p in (out / "stages").iterdir()) == stages
    rows = list(csv.DictReader(open(out / "figure1.csv")))
    assert [r["planner"] for r in rows] == BARS and {r["episodes_per_agent"] for r in rows} == {str(N)}
    phases = _phases("figure1", _plan("figure1", _builder(grid=(2 * N, N)), 1))
    assert [{s.key for s in phase} for phase in phases] == [
        {s.key for s in figure1_targets(figure1_stages(_builder(grid=(n,)), 1))} for n in (N, 2 * N)]


def test_quick_figure1_on_8x8_is_drawn_at_the_transfer_studys_n_and_the_full_size():
    quick = get_preset("quick")
    assert quick.for_level(LEVEL).figure1_grid == (SHORTFALL, 5000)
    assert quick.for_level("goto-distractor-large").figure1_grid == quick.for_level("goto").figure1_grid == ()
    builder = Builder(LEVEL, quick.for_level(LEVEL))
    assert figure1_grid(builder) == [5000] and figure1_grid(builder, shortfall=100) == [100, 5000]


def test_the_maze_figure1_leaves_out_the_example_bar_its_windowed_planners_cannot_have():
    """A planning window plans around the agent, and example frames are whole grids: `--window` refuses example
    conditioning, so the quick maze's Figure 1 has every bar but that one (it once failed the run there)."""
    quick = get_preset("quick")
    maze = Builder("goto-distractor-large", quick.for_level("goto-distractor-large"))
    assert figure1_bars(maze) == [bar for bar in BARS if bar != "pooled, example trajectory"]
    assert figure1_bars(Builder(LEVEL, quick.for_level(LEVEL))) == BARS
    (n, bars), = figure1_stages(maze, 1).items()
    assert list(bars) == figure1_bars(maze)
    planners = [s for s in closure(figure1_targets({n: bars})) if s.kind == "planner"]
    assert planners and all(s.config["train"].get("conditioning") != "example" for s in planners)


def test_the_full_size_is_table1s_and_figure1s_stages():
    builder = _builder(grid=(40,))  # the smoke data's 40 episodes per agent: no view, the data stage itself
    rows = transfer_stages(builder, 1)[40]
    table = table1_stages(builder, 1)
    model_keys = lambda runs: {s.inputs["model"].key for run in runs for s in run}  # noqa: E731
    assert model_keys(rows["IL-SA (own data)"]) == model_keys([table["IL-SA-Small"][0]["id"]])
    assert model_keys(rows["UCAP (action-space, pooled)"]) == model_keys([table["UCAP (action-space)"][0]["id"]])
    assert model_keys(rows["IL-CA-AH (pooled)"]) == model_keys([table["IL-CA-AH"][0]["id"]])
    figure1 = figure1_stages(builder, 1)[40]
    assert model_keys(rows["Single-agent planners (own data)"]) == model_keys(
        [list(run.values()) for run in figure1["single-agent small"]])
    assert all(s.kind != "subset" for s in closure([s for runs in rows.values() for run in runs for s in run]))


def test_a_figure1_panels_bars_label_with_the_same_ivds_and_distil_on_their_planners_own_data():
    """Below the full size, every bar of a panel labels with the agents' IVDs on their first N episodes (the
    single-agent small bar is the transfer study's stage itself), and a planner is distilled, and its dynamics
    learned, on the data it trained on (the large single-agent planner's 2N here, not the full data)."""
    preset = get_preset("demo").for_level(LEVEL).with_overrides(**{**SCALE, "distill": {"steps": 2}})
    builder = Builder(LEVEL, preset, train_agents=SPLIT["train_agents"], heldout_agents=SPLIT["heldout_agents"])
    figure1 = figure1_stages(builder, 1)[N]
    rows = transfer_stages(builder, 1)[N]
    assert [s.key for s in figure1["single-agent small"][0].values()] == [
        s.key for s in rows["Single-agent planners (own data)"][0]]
    for agent in ("standard", "wsad"):
        (ivd,) = {figure1[bar][0][agent].inputs[f"ivd:{agent}"].key for bar in BARS}
        assert ivd == builder.scarce(N).ivd(agent).key
    evaluation = figure1["single-agent large"][0]["standard"]
    distilled = evaluation.inputs["model"]
    planner = distilled.inputs["model"]
    assert distilled.kind == "distill" and planner.inputs["data"].config["episodes"] == 2 * N
    assert distilled.inputs["data"].key == evaluation.inputs["dynamics"].inputs["data"].key == planner.inputs["data"].key


def test_figure1_shares_the_transfer_studys_planners_and_its_large_set_is_the_pool_size(transfer):
    out, _ = transfer
    figure1 = figure1_stages(_builder(), 1)[N]
    rows = transfer_stages(_builder(), 1)[N]
    small = {s.inputs["model"].key for s in figure1["single-agent small"][0].values()}
    assert small == {s.inputs["model"].key for s in rows["Single-agent planners (own data)"][0]}
    (pooled,) = {s.key for s in figure1["pooled, action space"][0].values()}
    assert pooled == rows["UCAP (action-space, pooled)"][0][0].key
    large = figure1["single-agent large"][0]["standard"].inputs["model"]  # 2 agents x N: the standard agent's 2N
    view = large.inputs["data"]
    assert view.kind == "subset" and view.config["episodes"] == 2 * N and large.config["dataset"] == "standard-train"
    assert figure1_stages(_builder(grid=(40,)), 1)[40]["single-agent large"][0]["standard"].inputs["model"].config[
        "dataset"] == "standard-large"  # at the full size, the data stage's large set
    rows = list(csv.DictReader(open(out / "figure1.csv")))
    assert [r["planner"] for r in rows] == BARS and {r["episodes_per_agent"] for r in rows} == {str(N)}
    for r in rows:  # the standard agent's success, and the mean over both training agents
        evaluations = figure1[r["planner"]][0]
        assert float(r["standard_success"]) == pytest.approx(evaluations["standard"].result(out)["standard"], abs=1e-4)
        assert float(r["mean_success"]) == pytest.approx(
            np.mean([evaluations[a].result(out)[a] for a in ("standard", "wsad")]), abs=1e-4)
        episodes = evaluations["standard"].config["episodes"]  # one seed: the test episodes' binomial error alone
        assert float(r["mean_sampling_se"]) == pytest.approx(
            sampling_se([evaluations[a].result(out)[a] for a in ("standard", "wsad")], episodes), abs=1e-4)
        assert float(r["standard_sampling_se"]) == pytest.approx(
            sampling_se([float(r["standard_success"])], episodes), abs=1e-4)


def test_figure1_of_the_standard_agent_alone_trains_its_planners_only_and_evaluates_it_only():
    """The quick maze's figure (the paper's): single-agent planners for the standard agent, every pooled planner
    evaluated on it alone."""
    preset = get_preset("demo").for_level(LEVEL).with_overrides(**TINY, figure1_grid=(N,), figure1_agents=("standard",))
    bars = figure1_stages(Builder(LEVEL, preset, **SPLIT), 1)[N]
    everyone = figure1_stages(_builder(), 1)[N]
    for bar in BARS:
        (run,) = bars[bar]
        assert list(run) == ["standard"] and run["standard"].config["agents"] == ["standard"]
        assert run["standard"].inputs["model"].key == everyone[bar][0]["standard"].inputs["model"].key  # same model
    with pytest.raises(UcapError, match="figure1_agents left_right are not training agents"):
        figure1_stages(Builder(LEVEL, preset.with_overrides(figure1_agents=("left_right",)), **SPLIT), 1)


def test_the_quick_maze_figure_is_the_standard_agents():
    assert get_preset("quick").for_level("goto-distractor-large").figure1_agents == ("standard",)
    assert get_preset("quick").for_level(LEVEL).figure1_agents == ()


def test_the_quick_maze_trains_its_planners_at_four_noise_draws_a_window():
    """9,500 steps of 4 draws cost what 6,000 of one did (docs/performance.md#noise-draws-in-the-maze)."""
    maze = Builder("goto-distractor-large", get_preset("quick").for_level("goto-distractor-large"))
    train = maze.planner(0).config["train"]
    assert (train["noise_draws"], train["steps"], train["snapshot_steps"][-1]) == (4, 9500, 9500)
    assert "noise_draws" not in _builder().planner(0).config["train"]


def test_a_scarce_planner_with_noise_draws_keeps_whole_windows_in_its_batch():
    """A batch of N windows drawn at K noise levels holds N * K samples: the cut batch stays a multiple of K."""
    builder = _builder().scarce(N)
    train = builder.planner(0, dataset="standard-train", val="standard-val", noise_draws=4, batch_size=64)
    assert train.config["train"]["batch_size"] == 4 * N  # N windows, each at 4 noise levels
    assert builder.planner(0, dataset="standard-train", val="standard-val", batch_size=64).config["train"][
        "batch_size"] == N


def test_scarce_refuses_more_episodes_than_the_data_has():
    with pytest.raises(UcapError, match="41 episodes per agent is more than the smoke data's 40"):
        _builder().scarce(41)


def _rows(curves: dict) -> list[dict]:
    return [{"method": m, "episodes_per_agent": n, "success": s} for m, points in curves.items()
            for n, s in points.items()]


def test_sample_efficiency_is_the_smallest_n_that_solves_the_level():
    rows = _rows({"a": {30: 0.5, 100: 0.995, 300: 1.0}, "b": {30: 0.991, 100: 0.9}, "c": {30: 0.2, 100: 0.98}})
    assert sample_efficiency(rows, "a") == "30 < N <= 100"
    assert sample_efficiency(rows, "b") == "30"
    assert sample_efficiency(rows, "c") == "> 100"


def test_pooling_verdicts_compare_the_best_pooled_row_with_own_data_beyond_the_episodes_noise():
    rows = _rows({"IL-SA (own data)": {30: 0.5, 100: 0.9}, "IL-CA-Union (pooled)": {30: 0.7, 100: 0.8},
                  "IL-CA-AH (pooled)": {30: 0.6, 100: 0.85}, "Single-agent planners (own data)": {30: 0.4, 100: 0.9},
                  "UCAP (action-space, pooled)": {30: 0.4, 100: 0.95}})
    lines = pooling_verdicts(rows)  # no sampling error given: every gap counts
    assert lines[0].startswith("- N = 30: IL: pooling helps (IL-CA-Union (pooled) 0.700 against IL-SA (own data) "
                               "0.500, +0.200, 2 s.e. 0.000); planner: no clear difference")
    assert "N = 100: IL: pooling hurts (IL-CA-AH (pooled) 0.850" in lines[1]
    assert "planner: pooling helps (UCAP (action-space, pooled) 0.950 against Single-agent planners (own data) " \
           "0.900, +0.050, 2 s.e. 0.000)" in lines[1]
    # 6 agents x 16 test episodes: only the +0.200 is beyond twice the episodes' standard error
    for r in rows:
        r["sampling_se"] = sampling_se([r["success"]] * 6, 16)
    lines = pooling_verdicts(rows)
    assert lines[0].startswith("- N = 30: IL: pooling helps (IL-CA-Union (pooled) 0.700 against IL-SA (own data) "
                               "0.500, +0.200, 2 s.e. 0.138)")
    assert "IL: no clear difference (IL-CA-AH (pooled) 0.850 against IL-SA (own data) 0.900, -0.050, 2 s.e. 0.095)" \
        in lines[1]
    assert "planner: no clear difference (UCAP (action-space, pooled) 0.950 against Single-agent planners (own data) " \
           "0.900, +0.050, 2 s.e. 0.076)" in lines[1]


def test_the_sampling_error_of_a_mean_over_agents_is_the_binomial_one():
    assert sampling_se([0.5], 100) == pytest.approx(0.05)
    assert sampling_se([0.5, 0.5, 0.5, 0.5], 100) == pytest.approx(0.025)  # 4 agents: 4x the episodes
    assert sampling_se([1.0, 0.0], 50) == 0.0


def test_figure1s_n_is_where_single_agent_planners_fall_furthest_short_on_validation():
    pooled, single = VALIDATED
    rows = _rows({pooled: {30: 0.6, 100: 0.9, 300: 0.97}, single: {30: 0.5, 100: 0.6, 300: 0.9}})
    assert shortfall(rows) == 100
    tie = _rows({pooled: {30: 0.6, 100: 0.9}, single: {30: 0.5, 100: 0.8}})
    assert shortfall(tie) == 30  # the smaller N on a tie
