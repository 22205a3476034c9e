"""`ucap info PATH` on each kind of thing ucap writes."""

import json
import shutil

import pytest
from conftest import run_main


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """A tiny dataset and an IVD run trained on it, inside a directory of IVDs."""
    root = tmp_path_factory.mktemp("info")
    data, ivds = root / "std.zarr", root / "ivd"
    assert run_main(["data", "generate", "--level", "goto", "--agent", "standard", "--episodes", 6,
                     "--out", data, "--quiet"]).returncode == 0
    assert run_main(["train", "ivd", "--data", data, "--agent", "standard", "--steps", 4, "--batch-size", 8,
                     "--out", ivds / "standard", "--quiet"]).returncode == 0
    return root


def info(path) -> dict:
    result = run_main(["info", path, "--json"])
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout)


def test_a_dataset(written):
    got = info(written / "std.zarr")
    assert got["kind"] == "dataset (episodes)" and got["level"] == "goto"
    assert got["agents"] == {"standard": 6} and got["episodes"] == 6
    assert got["config"]["episodes"] == 6


def test_a_run_directory_and_its_checkpoint(written):
    run = info(written / "ivd" / "standard")
    assert run["kind"] == "ivd run" and run["level"] == "goto" and run["agents"] == ["standard"]
    assert run["steps"] == 4 and run["budget"]["samples"] == 32 and "cpu_minutes" in run["budget"]
    assert run["config"]["train"]["steps"] == 4
    checkpoint = info(written / "ivd" / "standard" / "best.pt")
    assert checkpoint["kind"] == "ivd checkpoint" and checkpoint["agents"] == ["standard"]


def test_a_directory_of_ivds(written):
    assert info(written / "ivd") == {"path": str(written / "ivd"), "kind": "ivd set", "agents": ["standard"]}


def test_a_stage(written, tmp_path):
    stage = tmp_path / "stages" / "ivd-abc"
    shutil.copytree(written / "ivd" / "standard", stage)
    (stage / "stage.json").write_text(json.dumps({"kind": "ivd", "config": {"agent": "standard"}, "inputs": {},
                                                  "result": {}, "seconds": 3.2, "finished": "now"}))
    got = info(stage)
    assert got["kind"] == "stage ivd (ivd run)" and got["agents"] == ["standard"]
    assert got["stage"]["config"] == {"agent": "standard"} and got["stage"]["seconds"] == 3


def test_a_stage_record(tmp_path):
    from ucap.experiments.stages import RECORD_ONLY

    stage = tmp_path / "stages" / "ivd-abc"
    stage.mkdir(parents=True)
    (stage / "stage.json").write_text(json.dumps({"kind": "ivd", "config": {"agent": "standard"}, "inputs": {},
                                                  "result": {"val_accuracy": 1.0}, "seconds": 3.2}))
    (stage / RECORD_ONLY).touch()
    got = info(stage)
    assert got["kind"] == "stage ivd (a record: its files are elsewhere, `ucap cache`)"
    assert got["stage"]["result"] == {"val_accuracy": 1.0}


def test_the_pretrained_bundle():
    got = info("pretrained:goto-distractor")
    assert got["kind"] == "pretrained bundle" and got["level"] == "goto-distractor"
    assert "wsad" in got["agents"] and got["models"]["planner"]["kind"] == "planner checkpoint"
    assert got["config"]["preset"] == "quick"


def test_the_text_form_names_kind_level_and_agents(written):
    text = run_main(["info", written / "ivd" / "standard"]).stdout
    assert "kind                 ivd run" in text and "agents" in text and "budget" in text


def test_something_else_is_one_error_line(tmp_path):
    (tmp_path / "notes.txt").write_text("hello")
    for path in (tmp_path, tmp_path / "notes.txt", tmp_path / "missing"):
        result = run_main(["info", path])
        assert result.returncode == 1 and result.stderr.startswith("ucap: error:")
