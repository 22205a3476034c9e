"""The command line: real sub-processes, real output, one-line errors."""

import json
import subprocess
import sys

import pytest
from conftest import error_exit_code


def ucap(*args):
    return subprocess.run([sys.executable, "-m", "ucap.cli", *args], capture_output=True, text=True)


def test_agents_json():
    out = ucap("agents", "--json")
    assert out.returncode == 0
    table = json.loads(out.stdout)
    assert [row["name"] for row in table[:9]] == ["standard", "no_left", "no_right", "diagonal", "wsad",
                                                  "dir8", "left_right", "all_diagonal", "all"]
    assert table[6]["actions"] == [16, 17, 1, 3, 4, 5, 6]


def test_expert_json():
    out = ucap("expert", "--level", "goto-distractor", "--agent", "standard,wsad", "--episodes", "12",
               "--seed", "5", "--json", "--quiet")
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert report["level"] == "goto-distractor"
    for name in ("standard", "wsad"):
        r = report["results"][name]
        assert r["episodes"] == 12 and r["success_rate"] == 1.0
        assert 4 <= r["mean_length"] <= r["max_length"]


def test_levels_table():
    out = ucap("levels", "--json")
    rows = {r["name"]: r for r in json.loads(out.stdout)}
    assert rows["goto-distractor-large"]["grid"] == [19, 19] and rows["goto"]["max_steps"] == 64


@pytest.mark.parametrize("args,needle", [
    (["expert", "--level", "goto", "--agent", "moonwalker"], "unknown agent"),
    (["expert", "--level", "nowhere"], "unknown level"),
    (["expert", "--level", "goto", "--episodes", "-3"], "--episodes"),
    (["expert", "--level", "goto", "--seed", "x"], "--seed"),
    (["expert"], "--level"),
    (["reproduce", "table1", "--out", "x", "--preset", "huge"], "--preset"),
    (["reproduce", "table1", "--out", "x", "--level", "nowhere"], "unknown level"),
    (["reproduce", "fewshot", "--out", "x", "--level", "nowhere"], "unknown level"),
    (["train", "planner", "--data", "d", "--out", "o", "--snapshot-minutes", "5,x"], "--snapshot-minutes"),
])
def test_bad_input_is_one_line_and_non_zero(args, needle):
    out = ucap(*args)
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("ucap: error:") and needle in lines[0]
    assert out.returncode == error_exit_code(lines[0])


def test_a_closed_pipe_ends_quietly():
    out = subprocess.run(f"{sys.executable} -m ucap.cli agents | head -1", shell=True, capture_output=True,
                         text=True)
    assert out.returncode == 0 and out.stdout.startswith("id") and out.stderr == ""
