"""The shared training loop's budgets: plateau stopping, CPU time, step snapshots."""

import itertools

import torch

from ucap.core.runtime import load_checkpoint, run_budget
from ucap.train.loop import LoopConfig, Run, fit


def _toy_run(out, scores):
    """A linear model whose scripted validation scores decide where the plateau is."""
    model = torch.nn.Linear(2, 1)
    scores = iter(scores)

    def loss(model, batch, rng, gen):
        return model(batch).pow(2).mean()

    def batches(start):
        return itertools.repeat(torch.ones(4, 2))

    return Run(kind="toy", out=out, model=model, loss=loss, batches=batches,
               validate=lambda ema, amp: {"val_loss": next(scores)},
               meta={"train_config": '{"batch_size": 4}'})


def _config(out, **kw):
    return LoopConfig(**{"steps": 100, "val_every": 10, "ckpt_every": 10, "warmup": 0, "precision": "fp32",
                         "device": "cpu", **kw})


def test_patience_stops_at_the_plateau_and_the_stopped_run_stays_finished(tmp_path):
    out = tmp_path / "run"
    fit(_toy_run(out, [3.0, 2.0, 2.5, 2.4, 9.0, 1.0]), _config(out, patience=3, snapshot_steps=(20, 90)),
        progress=False)
    last, best = load_checkpoint(out / "last.pt", "toy"), load_checkpoint(out / "best.pt", "toy")
    assert (last["step"], last["plateau"], best["step"]) == (50, True, 20)  # 3 validations without a gain
    budget = run_budget(out, "toy")
    assert (budget["steps"], budget["samples"], budget["best_step"]) == (50, 200, 20)
    assert budget["cpu_minutes"] > 0
    # the snapshot past the stop holds the final weights, at the final CPU time
    assert set(budget["snapshots"]) == {"snapshot-step20.pt", "snapshot-step90.pt"}
    assert budget["snapshots"]["snapshot-step20.pt"] <= budget["snapshots"]["snapshot-step90.pt"]
    assert torch.equal(load_checkpoint(out / "snapshot-step90.pt", "toy")["ema"]["weight"], last["ema"]["weight"])
    state = load_checkpoint(out / "last.pt", "toy")
    fit(_toy_run(out, []), _config(out, patience=3, snapshot_steps=(20, 90)), state=state, progress=False)
    assert load_checkpoint(out / "last.pt", "toy")["step"] == 50  # resuming a finished run trains no step


def test_without_patience_every_step_runs_and_cpu_time_adds_up_over_resumes(tmp_path):
    out = tmp_path / "run"
    fit(_toy_run(out, [3.0, 4.0, 5.0, 6.0]), _config(out, steps=40), stop_at=20, progress=False)
    first = load_checkpoint(out / "last.pt", "toy")
    fit(_toy_run(out, [7.0, 8.0]), _config(out, steps=40), state=first, progress=False)
    last = load_checkpoint(out / "last.pt", "toy")
    assert last["step"] == 40 and not last["plateau"]
    assert last["cpu_seconds"] >= first["cpu_seconds"] > 0


def test_the_fused_step_is_adamw_with_clipping_and_ema_as_written_out():
    """make_optimizer + optimize (fused AdamW, foreach clipping, foreach EMA) take the same steps as the
    per-tensor loop they replace: AdamW, clip_grad_norm_, then EMA with its warm-up, tensor by tensor."""
    import copy

    from ucap.train.loop import make_optimizer, optimize

    torch.manual_seed(0)
    config = _config(None, lr=1e-2, weight_decay=0.1, grad_clip=0.5, ema=0.9)
    # no bias before the batch norm: its gradient is rounding noise, which Adam would scale up to whole steps
    model = torch.nn.Sequential(torch.nn.Linear(3, 8, bias=False), torch.nn.BatchNorm1d(8), torch.nn.Linear(8, 1))
    reference, ema, ref_ema = copy.deepcopy(model), copy.deepcopy(model), copy.deepcopy(model)
    optimizer = make_optimizer(model, config)
    ref_opt = torch.optim.AdamW(reference.parameters(), lr=1e-2, weight_decay=0.1, foreach=False)
    for step in range(6):
        x = torch.randn(16, 3)
        optimize(model, ema, optimizer, model(x).pow(2).mean() * 50, step, config)
        ref_opt.zero_grad()
        (reference(x).pow(2).mean() * 50).backward()
        torch.nn.utils.clip_grad_norm_(reference.parameters(), 0.5, foreach=False)
        ref_opt.step()
        decay = min(0.9, (1 + step) / (10 + step))
        with torch.no_grad():
            for p_ema, p in zip(ref_ema.parameters(), reference.parameters()):
                p_ema.lerp_(p, 1 - decay)
            for b_ema, b in zip(ref_ema.buffers(), reference.buffers()):
                b_ema.copy_(b)
    for got, want in ((model, reference), (ema, ref_ema)):
        for a, b in zip(got.state_dict().values(), want.state_dict().values()):
            assert torch.allclose(a.float(), b.float(), atol=1e-6, rtol=1e-5)
    assert optimizer.param_groups[0]["fused"] or optimizer.param_groups[0]["foreach"]
