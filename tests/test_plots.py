"""Plots and GIFs explain themselves: titles name level, scale, seeds and episodes; error bars only with 2+ seeds;
GIF frames carry the instruction, the step and the outcome."""

import matplotlib.axes
import matplotlib.figure
import numpy as np
import pytest

from ucap.experiments.fewshot import fewshot_title, write_fewshot
from ucap.experiments.figure1 import error_bars, write_figure1
from ucap.experiments.graph import Builder
from ucap.experiments.presets import get_preset
from ucap.experiments.reproduce import scale_text


class _Done:
    """A finished evaluation stage: its result, success by agent."""

    def __init__(self, success):
        self.success = success

    def result(self, root):
        return {"standard": self.success, "wsad": self.success}


@pytest.fixture
def drawn(monkeypatch):
    """The titles and error bars every plot draws."""
    calls = {"titles": [], "yerr": []}
    for name in ("bar", "errorbar"):
        original = getattr(matplotlib.axes.Axes, name)

        def record(self, *args, _original=original, **kwargs):
            calls["yerr"].append(kwargs.get("yerr"))
            return _original(self, *args, **kwargs)
        monkeypatch.setattr(matplotlib.axes.Axes, name, record)
    original_title = matplotlib.axes.Axes.set_title
    monkeypatch.setattr(matplotlib.axes.Axes, "set_title",
                        lambda self, text, *a, **k: calls["titles"].append(text) or original_title(self, text, *a, **k))
    return calls


def test_error_bars_need_a_standard_error_for_every_point():
    assert error_bars([None, None]) is None and error_bars([0.02, None]) is None
    assert error_bars([0.02, 0.01]) == [0.02, 0.01]


@pytest.mark.parametrize("seeds", [1, 2])
def test_figure1_has_error_bars_only_with_two_seeds_and_labels_its_bars(tmp_path, drawn, seeds, monkeypatch):
    labels = []
    original = matplotlib.axes.Axes.bar_label
    monkeypatch.setattr(matplotlib.axes.Axes, "bar_label",
                        lambda self, bars, labels_=None, **k: labels.append(k.get("labels")) or original(self, bars, **k))
    suptitles = []
    original_suptitle = matplotlib.figure.Figure.suptitle
    monkeypatch.setattr(matplotlib.figure.Figure, "suptitle",
                        lambda self, text, **k: suptitles.append(text) or original_suptitle(self, text, **k))
    se = None if seeds == 1 else 0.02
    rows = [{"episodes_per_agent": n, "planner": bar, "standard_success": 0.9, "standard_stderr": se,
             "mean_success": 0.8, "mean_stderr": se, "seeds": seeds, "agents": 6}
            for n in (300, 5000) for bar in ("single-agent small", "pooled, action space")]
    title = f"Figure 1 ({scale_text('goto-distractor', 'demo', seeds)}, 64 test episodes per agent)"
    write_figure1(rows, tmp_path, title)
    assert len(drawn["yerr"]) >= 4 and all((y is None) == (seeds == 1) for y in drawn["yerr"])  # 2 N x 2 views
    assert labels == [["0.900", "0.900"], ["0.800", "0.800"]] * 2
    assert "preset demo" in suptitles[0] and f"{seeds} seed" in suptitles[0] and "64 test episodes" in suptitles[0]
    assert [t for t in drawn["titles"] if "N = " in t] == [
        "N = 300 episodes per agent: the standard agent", "N = 300 episodes per agent: mean over 6 training agents",
        "N = 5,000 episodes per agent: the standard agent", "N = 5,000 episodes per agent: mean over 6 training agents"]


def test_figure1_of_one_agent_has_one_panel_per_n(tmp_path, drawn):
    rows = [{"episodes_per_agent": 1000, "planner": bar, "standard_success": 0.5, "standard_stderr": None,
             "mean_success": 0.5, "mean_stderr": None, "seeds": 1, "agents": 1}
            for bar in ("single-agent small", "pooled, action space")]
    write_figure1(rows, tmp_path, "Figure 1 (goto-distractor-large, preset quick, 1 seed)")
    assert [t for t in drawn["titles"] if "N = " in t] == ["N = 1,000 episodes per agent: the standard agent"]


def test_the_fewshot_plot_names_seeds_and_episodes_and_draws_no_bars_with_one_seed(tmp_path, drawn):
    title = fewshot_title(Builder("goto-distractor", get_preset("demo")), "demo", 1)
    assert "preset demo, 1 seed(s), 12 test episodes per agent" in title
    rows = [{"method": "UCAP, new IVD only", "episodes": n, "seeds": 1, "success": 0.5, "success_se": None,
             "success_left_right": 0.5} for n in (10, 100)]
    ivd_rows = [{"episodes": n, "heldout_episodes": 1, "seeds": 1, "val_accuracy": 0.9, "val_accuracy_se": None,
                 "val_accuracy_left_right": 0.9, "heldout_accuracy": 1.0, "heldout_accuracy_se": None, "steps": 10,
                 "batch_size": 8, "cpu_minutes": 0.1} for n in (10, 100)]
    write_fewshot(rows, ivd_rows, tmp_path, title)
    assert drawn["yerr"] and all(y is None for y in drawn["yerr"])


def test_scale_text_says_level_scale_and_seeds():
    assert scale_text("goto", "quick", 2) == "goto, preset quick, 2 seeds"
    assert scale_text("goto", "demo", 1) == "goto, preset demo, 1 seed"


def test_gif_frames_show_the_instruction_the_step_and_the_outcome(monkeypatch):
    from ucap.act.methods import build_method
    from ucap.core.embodiments import get_embodiment
    from ucap.eval.render import caption, render_episode

    image = np.zeros((32, 200, 3), np.uint8)
    captioned = caption(image, "go to the red ball | step 0 of 18")
    assert captioned.shape == (48, 200, 3) and (captioned[:16] < 255).any()  # text drawn on the white band

    import ucap.eval.render

    shown = []
    monkeypatch.setattr(ucap.eval.render, "caption", lambda img, text, **k: shown.append(text) or caption(img, text, **k))
    images, success = render_episode("goto", get_embodiment("standard"), 0, build_method("goto", expert=True).make())
    assert success and len(images) == len(shown)
    assert shown[0].endswith("| step 0 of 18") and shown[0].startswith("go to the")
    assert shown[-1].endswith(f"success after {len(images) - 1} steps")
