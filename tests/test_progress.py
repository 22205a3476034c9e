"""`ucap reproduce` reports its progress over stages: done of total, and the time left estimated from them."""

import json

from ucap.experiments.executor import progress_line, run_pipeline
from ucap.experiments.graph import Builder
from ucap.experiments.presets import get_preset


class _MarkDone:
    """An executor that marks each stage done without running it."""

    def submit(self, stage, root):
        stage.path(root).mkdir(parents=True)
        (stage.path(root) / "stage.json").write_text(json.dumps({"result": {}}))
        return stage

    def wait_any(self, futures):
        return futures[:1]

    def outcome(self, future):
        return None

    def close(self):
        pass


def test_the_time_left_is_the_mean_stage_time_times_the_stages_left():
    assert progress_line(1, 4, 120.0, width=8) == "[##------] 1/4 stages, 2 min so far, about 6 min left"
    assert progress_line(0, 4, 0.0, width=4) == "[----] 0/4 stages, 0 s so far"
    assert progress_line(4, 4, 30.0, width=4) == "[####] 4/4 stages, 30 s so far"


def test_each_finished_stage_reports_done_of_total(tmp_path):
    builder = Builder("goto-distractor", get_preset("demo"))
    il = builder.il(0, "union")
    lines = []
    run_pipeline([builder.evaluate(il, ["wsad"])], tmp_path, _MarkDone(), report=lines.append)
    done = [line for line in lines if line.lstrip().startswith("done")]
    assert lines[0].startswith("3 stages, 0 cached, 3 to run")
    assert [line.split("] ")[1].split(" stages")[0] for line in done] == ["1/3", "2/3", "3/3"]
    assert "left" in done[0] and "left" not in done[-1]


def test_cached_stages_do_not_count(tmp_path):
    builder = Builder("goto-distractor", get_preset("demo"))
    il = builder.il(0, "union")
    run_pipeline([il], tmp_path, _MarkDone(), report=lambda _: None)
    lines = []
    run_pipeline([builder.evaluate(il, ["wsad"])], tmp_path, _MarkDone(), report=lines.append)
    assert lines[0].startswith("3 stages, 2 cached, 1 to run")
    assert "1/1 stages" in lines[-1]
