"""``--noise-draws``: each window denoised at several noise levels, its conditioning computed once."""

import pytest
import torch
from test_planner import _config, datasets  # noqa: F401  (the module's data fixture)

from ucap.core.errors import UcapError
from ucap.models.planner.codec import get_codec
from ucap.models.planner.model import PLANNER_PRESETS, PlannerConfig, PlannerNet, agent_condition, build_denoiser
from ucap.models.planner.route import RouteStage
from ucap.train.planner import train_planner

torch.set_num_threads(1)


def test_repeated_conditioning_is_the_conditioning_of_the_tiled_batch():
    """Preparing 2 windows' conditioning and tiling it 3 times feeds the denoiser exactly what preparing the
    6 tiled windows would: the draws differ only by their noise."""
    torch.manual_seed(0)
    config = PlannerConfig(grid=(8, 8), unet=PLANNER_PRESETS["tiny"].unet, text_dim=16, goal_head=True,
                           route="input", window=5, text="planes", layout="stacked", codec="field")
    c = get_codec(config.codec)
    denoiser = build_denoiser(config).eval()
    cond = {"x0": torch.randn(2, c.context_channels, 5, 5), "text": torch.randn(2, 16),
            "agent": agent_condition(config, [0, 7]), "scene": torch.randn(2, c.context_channels, 8, 8),
            "origin": torch.tensor([[0, 1], [3, 2]])}
    tiled = {k: v.repeat(3, *(1,) * (v.dim() - 1)) for k, v in cond.items()}
    x, sigma = torch.randn(6, c.channels, 3, 5, 5), torch.tensor([80.0, 1.0, 0.01, 5.0, 0.3, 2.0])
    with torch.no_grad():
        once = denoiser(x, sigma, prepared=denoiser.net.prepare(**cond)["prepared"].repeated(3))
        assert torch.allclose(once, denoiser(x, sigma, **tiled), atol=1e-6)


def test_the_route_stage_runs_once_per_window_and_the_denoiser_once_per_draw(datasets, tmp_path, monkeypatch):  # noqa: F811
    """A maze run with 4 draws and batches of 8: each training step routes 2 windows and denoises 8 samples;
    validation is unchanged (one draw per window, comparable with any run's)."""
    seen = {"route": [], "denoiser": []}
    route_forward, net_forward = RouteStage.forward, PlannerNet.forward

    def route(self, x, *args, **kwargs):
        seen["route"].append((torch.is_grad_enabled(), x.shape[0]))
        return route_forward(self, x, *args, **kwargs)

    def denoiser(self, x, *args, **kwargs):
        seen["denoiser"].append((torch.is_grad_enabled(), x.shape[0]))
        return net_forward(self, x, *args, **kwargs)

    monkeypatch.setattr(RouteStage, "forward", route)
    monkeypatch.setattr(PlannerNet, "forward", denoiser)
    run = train_planner(_config(datasets, tmp_path / "maze", data=str(datasets["maze"]), val_data=None, steps=2,
                                val_every=2, batch_size=8, noise_draws=4, route="input", window=9), progress=False)
    assert (run / "best.pt").exists()
    training = {name: [n for grad, n in calls if grad] for name, calls in seen.items()}
    validation = {name: {n for grad, n in calls if not grad} for name, calls in seen.items()}
    assert training == {"route": [2, 2], "denoiser": [8, 8]}
    assert validation["route"] == validation["denoiser"] and len(validation["route"]) == 1


@pytest.mark.parametrize("overrides,match", [
    (dict(batch_size=16, noise_draws=3), "must divide"),
    (dict(route="head", noise_draws=2), "--route head"),
])
def test_noise_draws_that_cannot_share_the_conditioning_are_refused(datasets, tmp_path, overrides, match):  # noqa: F811
    with pytest.raises(UcapError, match=match):
        train_planner(_config(datasets, tmp_path / "run", **overrides), progress=False)


def test_a_distillation_cannot_draw_several_noise_levels(datasets, tmp_path):  # noqa: F811
    teacher = train_planner(_config(datasets, tmp_path / "teacher", steps=2), progress=False)
    with pytest.raises(UcapError, match="--distill"):
        train_planner(_config(datasets, tmp_path / "student", distill=str(teacher), noise_draws=2), progress=False)
