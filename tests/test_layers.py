"""The layers of the package, read from its imports: none runs back up, and a planted one is caught."""

from __future__ import annotations

import shutil

from ucap.core.imports import LAYERS, PACKAGE, closure, graph, layer_of, module_files, upward_imports
from ucap.experiments.jobs import code


def test_no_import_runs_back_up_the_layers():
    assert upward_imports(graph()) == []


def test_every_module_is_in_a_layer():
    assert {layer_of(m) for m in module_files()} - {None} <= set(LAYERS)


def _planted(tmp_path, file: str, line: str):
    copy = tmp_path / "ucap"
    shutil.copytree(PACKAGE, copy, ignore=shutil.ignore_patterns("*.pt", "*.json", "__pycache__"))
    target = copy / file
    target.write_text(target.read_text() + f"\n\ndef _planted():\n    {line}\n")
    graph.cache_clear()
    try:
        return upward_imports(graph(copy))
    finally:
        graph.cache_clear()


def test_a_planted_upward_import_is_caught_even_inside_a_function(tmp_path):
    assert _planted(tmp_path, "models/ivd.py", "from ucap.experiments.presets import get_preset") == [
        "ucap.models.ivd -> ucap.experiments.presets (models -> experiments)"]


def test_acting_and_training_stand_side_by_side(tmp_path):
    """Same rank, other layer: inference never imports training code, nor training inference code."""
    assert _planted(tmp_path, "act/methods.py", "import ucap.train.loop") == [
        "ucap.act.methods -> ucap.train.loop (act -> train)"]


def test_a_stage_kind_is_keyed_on_the_files_its_entry_modules_reach():
    """``jobs.code()`` is the import closure: evaluation runs the snapping code and the learned dynamics but no
    trainer; an IVD stage runs its trainer and loop but nothing of acting or evaluation."""
    evaluate, ivd = set(code()["evaluate ucap"]), set(code()["ivd"])
    assert {"act/snap.py", "act/methods.py", "models/dynamics.py", "eval/evaluate.py"} <= evaluate
    assert not any(f.startswith("train/") for f in evaluate)
    assert {"train/ivd.py", "train/loop.py", "models/ivd.py", "data/windows.py"} <= ivd
    assert not any(f.startswith(("act/", "eval/", "experiments/")) for f in ivd)
    assert all((PACKAGE / f).is_file() for files in code().values() for f in files)
    assert closure(("ucap.core.errors",)) == ("core/errors.py",)
