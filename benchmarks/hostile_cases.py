"""The hostile probe's cases (benchmarks/hostile_probe.py), by class: what a new user would try."""

from __future__ import annotations

import shutil
import signal
from pathlib import Path

from hostile_tools import (EVAL, GEN, IL, IVD, LOCKED, PLANNER, Case, _dead_pid, act_case, case_dir, copy_of,
                           edit_attrs, edit_ckpt, edit_json, files, flip, full_disk, h5_edit, hold_lock, image_with,
                           killed_then_again, large_grid, long_agent, loop, minari_edited, mix_then_train,
                           out_in_case, plain_zarr, signal_case, two_at_once, _no_agent, _two_agents)


# --- the cases, by class -----------------------------------------------------------------------------

def cases() -> list[Case]:
    import numpy as np

    C = []

    def add(cls, name, run, **kw):
        C.append(Case(cls, name, run, **kw))

    # bounds: every size option, refused before any work
    for name, args, needle in [
        ("evaluate-episodes-zero", [*EVAL, "--expert", "--episodes", "0"], "--episodes"),
        ("evaluate-episodes-negative", [*EVAL, "--expert", "--episodes", "-3"], "--episodes"),
        ("evaluate-episodes-huge", [*EVAL, "--expert", "--episodes", "10000000000"], "<= 100000"),
        ("evaluate-episodes-text", [*EVAL, "--expert", "--episodes", "many"], "--episodes"),
        ("expert-episodes-huge", ["expert", "--level", "goto", "--episodes", "10000000000"], "<="),
        ("nfe-zero", [*EVAL, "--planner", "{planner}", "--ivd", "{ivd}", "--nfe", "0"], "--nfe"),
        ("nfe-huge", [*EVAL, "--planner", "{planner}", "--ivd", "{ivd}", "--nfe", "1000000"], "<= 1000"),
        ("candidates-huge", [*EVAL, "--planner", "{planner}", "--ivd", "{ivd}", "--candidates", "5000"], "<= 64"),
        ("execute-zero", [*EVAL, "--planner", "{planner}", "--ivd", "{ivd}", "--execute", "0"], "--execute"),
        ("batch-size-zero", [*IL, "--data", "{goto}", "--out", "{x}", "--batch-size", "0"], "--batch-size"),
        ("batch-size-huge", [*IL, "--data", "{goto}", "--out", "{x}", "--batch-size", "10000000000"], "<= 65536"),
        ("il-channels-huge", [*IL, "--data", "{goto}", "--out", "{x}", "--channels", "10000000"], "<= 1024"),
        ("il-channels-zero", [*IL, "--data", "{goto}", "--out", "{x}", "--channels", "0"], "--channels"),
        ("ivd-channels-huge", [*IVD, "--data", "{goto}", "--out", "{x}", "--channels", "1000000"], "<= 1024"),
        ("ivd-blocks-huge", [*IVD, "--data", "{goto}", "--out", "{x}", "--blocks", "100000"], "<= 64"),
        ("ivd-too-big-for-memory", [*IVD, "--data", "{goto}", "--out", "{x}", "--channels", "1024", "--blocks",
                                    "64"], "of memory"),
        ("planner-window-huge", [*PLANNER, "--data", "{goto}", "--out", "{x}", "--window", "1000"], "<= 64"),
        ("planner-window-past-grid", [*PLANNER, "--data", "{goto}", "--out", "{x}", "--window", "9"],
         "larger than the grid"),
        ("planner-noise-draws-huge", [*PLANNER, "--data", "{goto}", "--out", "{x}", "--noise-draws", "1000000"],
         "--noise-draws"),
        ("planner-distill-nfe-huge", [*PLANNER, "--data", "{goto}", "--out", "{x}", "--distill", "{planner}",
                                      "--distill-nfe", "1000000"], "--distill-nfe"),
        ("steps-zero", [*IL, "--data", "{goto}", "--out", "{x}", "--steps", "0"], "--steps"),
        ("warmup-negative", [*IL, "--data", "{goto}", "--out", "{x}", "--warmup", "-1"], "--warmup"),
        ("generate-episodes-huge", [*GEN, "--episodes", "1000000000000", "--out", "{x}"], "--episodes"),
        ("generate-episodes-zero", [*GEN, "--episodes", "0", "--out", "{x}"], "--episodes"),
        ("generate-workers-huge", [*GEN, "--workers", "1000000", "--out", "{x}"], "<= 512"),
        ("generate-workers-zero", [*GEN, "--workers", "0", "--out", "{x}"], "--workers"),
        ("generate-min-length-unreachable", [*GEN, "--min-length", "1000000", "--out", "{x}"], "--min-length"),
        ("generate-seed-negative", [*GEN, "--seed", "-1", "--out", "{x}"], "--seed"),
        ("generate-shard-zero-of-zero", [*GEN, "--shard", "0/0", "--out", "{x}"], "--shard"),
        ("generate-shard-past", [*GEN, "--shard", "3/2", "--out", "{x}"], "--shard"),
        ("examples-per-agent-huge", ["data", "examples", "--level", "goto", "--per-agent", "1000000000000",
                                     "--out", "{x}"], "--per-agent"),
        ("render-budget-huge", ["render", "--level", "goto", "--expert", "--budget", "1000000000000", "--out",
                                "{x}.gif"], "--budget"),
        ("reproduce-seeds-huge", ["reproduce", "table1", "--preset", "demo", "--seeds", "1000000", "--out", "{x}",
                                  "--write-only"], "--seeds"),
        ("reproduce-workers-huge", ["reproduce", "table1", "--preset", "demo", "--workers", "100000", "--out",
                                    "{x}"], "<= 512"),
        ("reproduce-transfer-n-huge", ["reproduce", "transfer", "--preset", "demo", "--transfer-n",
                                       "10,1000000000000", "--out", "{x}", "--write-only"], "more than the demo data's"),
        ("reproduce-episodes-huge", ["reproduce", "table1", "--preset", "demo", "--episodes", "10000000000",
                                     "--out", "{x}"], "<= 100000"),
        ("finetune-steps-zero", ["finetune", "il", "--from", "{il}", "--data", "{goto}", "--agent", "standard",
                                 "--steps", "0", "--out", "{x}", "--quiet"], "--steps"),
    ]:
        add("bounds", name, args, needle=needle, setup=out_in_case)
    add("bounds", "il-channels-1024-fits", [*IL, "--data", "{goto}", "--out", "{x}", "--channels", "256",
                                            "--batch-size", "4"], ok=True, setup=out_in_case)
    add("bounds", "generate-block-size-past-the-episodes", [*GEN, "--block-size", "1000000000000", "--out", "{x}"],
        ok=True, setup=out_in_case)
    add("bounds", "planner-window-8-fits", [*PLANNER, "--data", "{goto}", "--out", "{x}", "--window", "8"], ok=True,
        setup=out_in_case)

    # NaN and inf
    for option, value, base in [("--lr", "nan", IL), ("--lr", "inf", IL), ("--lr", "-inf", IL), ("--ema", "nan", IL),
                                ("--grad-clip", "inf", IL), ("--grad-clip", "nan", IL), ("--weight-decay", "nan", IL),
                                ("--goal-loss", "nan", IL), ("--max-minutes", "nan", IL),
                                ("--max-minutes", "inf", IL), ("--noise-mean", "nan", PLANNER),
                                ("--noise-std", "inf", PLANNER), ("--route-loss", "nan", PLANNER),
                                ("--goal-loss", "inf", PLANNER)]:
        add("NaN/inf", f"{base[1]}{option}-{value}", [*base, "--data", "{goto}", "--out", "{x}", option, value],
            needle=option, setup=out_in_case)
    add("NaN/inf", "finetune-replay-fraction-nan", ["finetune", "il", "--from", "{il}", "--data", "{goto}",
                                                    "--agent", "standard", "--replay-fraction", "nan", "--out",
                                                    "{x}", "--quiet"], needle="--replay-fraction", setup=out_in_case)
    add("NaN/inf", "checkpoint-weights-nan", [*EVAL, "--policy", "{x}"], needle="checksum",
        setup=copy_of("il", edit_ckpt(lambda c: next(iter(c["ema"].values())).fill_(float("nan")))))

    # act(): malformed observations
    for name, change, ok in [
        ("valid", lambda o: o, True),
        ("more-distractors", lambda o: __import__("ucap.world.envs", fromlist=["make_env"]).make_env(
            "goto-distractor").reset(seed=2)[0], True),
        ("none", lambda o: None, False),
        ("a-list", lambda o: [o["image"], o["direction"], o["mission"]], False),
        ("no-image", lambda o: {k: v for k, v in o.items() if k != "image"}, False),
        ("no-mission", lambda o: {k: v for k, v in o.items() if k != "mission"}, False),
        ("image-float", lambda o: {**o, "image": o["image"].astype(np.float64)}, False),
        ("image-int64", lambda o: {**o, "image": o["image"].astype(np.int64)}, False),
        ("image-nested-list", lambda o: {**o, "image": o["image"].tolist()}, False),
        ("image-2d", lambda o: {**o, "image": o["image"][..., 0]}, False),
        ("image-4-channels", lambda o: {**o, "image": np.concatenate([o["image"], o["image"][..., :1]], -1)}, False),
        ("image-transposed-channels", lambda o: {**o, "image": np.ascontiguousarray(o["image"].transpose(2, 0, 1))},
         False),
        ("image-empty", lambda o: {**o, "image": np.zeros((0, 0, 3), np.uint8)}, False),
        ("image-code-255", image_with(lambda im: im.__setitem__((0, 0, 0), 255)), False),
        ("image-colour-200", image_with(lambda im: im.__setitem__((0, 0, 1), 200)), False),
        ("image-state-9", image_with(lambda im: im.__setitem__((0, 0, 2), 9)), False),
        ("two-agents", image_with(_two_agents), False),
        ("no-agent", image_with(_no_agent), False),
        ("direction-5", lambda o: {**o, "direction": 5}, False),
        ("direction-negative", lambda o: {**o, "direction": -1}, False),
        ("direction-text", lambda o: {**o, "direction": "0"}, False),
        ("direction-float-nan", lambda o: {**o, "direction": float("nan")}, False),
        ("direction-true", lambda o: {**o, "direction": True}, False),
        ("mission-none", lambda o: {**o, "mission": None}, False),
        ("mission-empty", lambda o: {**o, "mission": ""}, False),
        ("mission-pickup", lambda o: {**o, "mission": "pick up the red ball"}, False),
        ("mission-bytes", lambda o: {**o, "mission": o["mission"].encode()}, False),
        ("grid-19x19", lambda o: __import__("ucap.world.envs", fromlist=["make_env"]).make_env(
            "goto-distractor-large").reset(seed=1)[0], False),
    ]:
        add("act() observations", name, act_case(change), ok=ok)

    # flipped bytes
    for name, source, file, at, args in [
        ("il-best-10pc", "il", "best.pt", 0.1, [*EVAL, "--policy", "{x}"]),
        ("il-best-50pc", "il", "best.pt", 0.5, [*EVAL, "--policy", "{x}"]),
        ("il-best-90pc", "il", "best.pt", 0.9, [*EVAL, "--policy", "{x}"]),
        ("il-last-resume", "il", "last.pt", 0.5, [*IL, "--data", "{goto}", "--out", "{x}", "--resume", "--steps",
                                                  "4"]),
        ("ivd-best", "ivd", "best.pt", 0.5, [*EVAL, "--oracle-planner", "--ivd", "{x}"]),
        ("planner-best", "planner", "best.pt", 0.5, [*EVAL, "--planner", "{x}", "--ivd", "{ivd}"]),
        ("planner-info", "planner", "best.pt", 0.6, ["info", "{x}/best.pt"]),
        ("dataset-frames-chunk", "goto", "frames/c/*/*/*/*", 0.5, [*IL, "--data", "{x}", "--out", "{x}.run"]),
        ("dataset-actions-chunk", "goto", "actions/c/*", 0.5, ["data", "info", "{x}"]),
        ("dataset-zarr-json", "goto", "zarr.json", 0.5, ["data", "info", "{x}"]),
        ("dataset-episode-agent", "goto", "episode_agent/c/*", 0.5, ["data", "info", "{x}"]),
        ("dynamics-json", "dyn", "dynamics.json", 0.5, [*EVAL, "--planner", "{planner}", "--ivd", "{ivd}",
                                                        "--dynamics-model", "{x}"]),
        ("shard-json", "shard0", "shard.json", 0.5, ["data", "merge", "{x}", "{shard1}", "--out", "{x}.m"]),
        ("il-config-json", "il", "config.json", 0.3, [*IL, "--data", "{goto}", "--out", "{x}", "--resume",
                                                     "--steps", "4"]),
    ]:
        add("flipped bytes", name, args, setup=copy_of(source, flip(file, at)))
    # the zip directory's comment length: a byte no reader uses, so what is loaded is still what was saved
    add("flipped bytes", "il-best-last-byte", [*EVAL, "--policy", "{x}"], ok=True,
        setup=copy_of("il", flip("best.pt", 1.0)))
    add("flipped bytes", "report-flipped-force", [*EVAL, "--expert", "--out", "{x}/r.json", "--force"],
        setup=lambda w, n: (shutil.copy(w["report"], case_dir(w, n) / "r.json"),
                            flip("r.json", 0.5)(case_dir(w, n)), {"x": str(case_dir(w, n))})[-1])

    # kill -9, then --resume (or the same command again)
    for name, args, marker, again in [
        ("train-il", [*IL, "--steps", "3000", "--ckpt-every", "5", "--val-every", "5"], "last.pt", ["--resume",
                                                                                                    "--steps", "12"]),
        ("train-ivd", [*IVD, "--steps", "3000", "--ckpt-every", "5", "--val-every", "5"], "last.pt",
         ["--resume", "--steps", "12"]),
        ("train-planner", [*PLANNER, "--steps", "3000", "--ckpt-every", "3", "--val-every", "3"], "last.pt",
         ["--resume", "--steps", "6"]),
        ("generate", ["data", "generate", "--level", "goto", "--agent", "standard", "--episodes", "400",
                      "--block-size", "20", "--quiet"], ".parts", []),
    ]:
        add("kill -9 then --resume", name, killed_then_again(args, marker, again), ok=True)

    # metadata edits: every byte a command trusts is under a digest
    for name, source, edit, args in [
        ("ckpt-level", "il", edit_ckpt(lambda c: c.update(level="goto-distractor")),
         ["evaluate", "--level", "goto-distractor", "--policy", "{x}", "--episodes", "1", "--quiet"]),
        ("ckpt-missions-reversed", "il", edit_ckpt(lambda c: c.update(missions=c["missions"][::-1])),
         [*EVAL, "--policy", "{x}"]),
        ("ckpt-format", "il", edit_ckpt(lambda c: c.update(format="ucap-ivd")), [*EVAL, "--policy", "{x}"]),
        ("ckpt-config", "il", edit_ckpt(lambda c: c.update(policy_config=c["policy_config"].replace(
            '"channels": 8', '"channels": 9'))), [*EVAL, "--policy", "{x}"]),
        ("ckpt-embodiments", "il", edit_ckpt(lambda c: c.update(embodiments=[])), [*EVAL, "--policy", "{x}"]),
        ("ckpt-digest-deleted", "il", edit_ckpt(lambda c: (c.pop("sha256", None), c.update(level="x"))),
         [*EVAL, "--policy", "{x}"]),
        ("ivd-ckpt-agent", "ivd", edit_ckpt(lambda c: c.update(agent="wsad")),
         [*EVAL, "--oracle-planner", "--ivd", "{x}"]),
        ("planner-ckpt-level", "planner", edit_ckpt(lambda c: c.update(level="goto-distractor")),
         [*EVAL, "--planner", "{x}", "--ivd", "{ivd}"]),
        ("dataset-level", "goto", edit_attrs(lambda a: a.update(level="goto-distractor")), ["data", "info", "{x}"]),
        ("dataset-missions", "goto", edit_attrs(lambda a: a.update(missions=a["missions"][::-1])),
         [*IL, "--data", "{x}", "--out", "{x}.run"]),
        ("dataset-grid", "goto", edit_attrs(lambda a: a.update(grid=[9, 9])), ["data", "info", "{x}"]),
        ("dataset-split", "test", edit_attrs(lambda a: a.update(split="train")),
         [*IL, "--data", "{x}", "--out", "{x}.run"]),
        ("dataset-digest-deleted-level", "goto",
         edit_attrs(lambda a: (a.pop("attrs_sha256"), a.update(level="goto-distractor"))), ["data", "info", "{x}"]),
        ("dataset-checksums-emptied", "goto", edit_attrs(lambda a: a.update(checksums={})), ["data", "info", "{x}"]),
        ("dynamics-level", "dyn", edit_json("dynamics.json", lambda r: r["meta"].update(level="goto-distractor")),
         [*EVAL, "--planner", "{planner}", "--ivd", "{ivd}", "--dynamics-model", "{x}"]),
        ("dynamics-tables-emptied", "dyn", edit_json("dynamics.json", lambda r: r.update(motion=[], stay=[])),
         [*EVAL, "--planner", "{planner}", "--ivd", "{ivd}", "--dynamics-model", "{x}"]),
        ("dynamics-digest-deleted", "dyn", edit_json("dynamics.json", lambda r: r.pop("sha256")),
         [*EVAL, "--planner", "{planner}", "--ivd", "{ivd}", "--dynamics-model", "{x}"]),
        ("shard-config", "shard0", edit_json("shard.json", lambda r: r["config"].update(episodes=80)),
         ["data", "merge", "{x}", "{shard1}", "--out", "{x}.m"]),
        ("shard-a-list", "shard0", edit_json("shard.json", lambda r: []),
         ["data", "merge", "{x}", "{shard1}", "--out", "{x}.m"]),
    ]:
        add("metadata edits", name, args, setup=copy_of(source, edit))
    # config.json is the run's record for people: the sealed checkpoint decides what a resume must match
    add("metadata edits", "run-config-edited-resume", [*IL, "--data", "{goto}", "--out", "{x}", "--resume", "--steps",
                                                       "4"], ok=True,
        setup=copy_of("il", edit_json("config.json", lambda r: r["train"].update(lr=0.5))))
    add("metadata edits", "run-config-edited-resume-other-lr", [*IL, "--data", "{goto}", "--out", "{x}", "--resume",
                                                                "--steps", "4", "--lr", "0.5"], needle="--lr",
        setup=copy_of("il", edit_json("config.json", lambda r: r["train"].update(lr=0.5))))
    add("metadata edits", "report-level-edited-force", [*EVAL, "--expert", "--out", "{x}/r.json", "--force"],
        needle="not a ucap evaluation report",
        setup=lambda w, n: (shutil.copy(w["report"], case_dir(w, n) / "r.json"),
                            edit_json("r.json", lambda r: r.update(level="gd"))(case_dir(w, n)),
                            {"x": str(case_dir(w, n))})[-1])
    for name, change, needle in [("action-99", h5_edit("actions", 99), ""),
                                 ("image-code-200", h5_edit("observations/image", 200), ""),
                                 ("mission-changed", h5_edit("actions", 1), "")]:
        add("metadata edits", f"minari-{name}", ["data", "import", "--format", "minari", "{x}", "--out", "{y}"],
            needle=needle, setup=minari_edited(change))

    # splits stay split
    for name, args, needle in [
        ("il-on-test", [*IL, "--data", "{test}", "--out", "{x}"], "test layouts"),
        ("ivd-on-test", [*IVD, "--data", "{test}", "--out", "{x}"], "test layouts"),
        ("planner-on-test", [*PLANNER, "--data", "{test}", "--out", "{x}"], "test layouts"),
        ("dynamics-on-test", ["train", "dynamics", "--data", "{test}", "--out", "{x}", "--quiet"], "test layouts"),
        ("finetune-on-test", ["finetune", "il", "--from", "{il}", "--data", "{test}", "--agent", "standard",
                              "--steps", "1", "--out", "{x}", "--quiet"], "test layouts"),
        ("il-val-is-test", [*IL, "--data", "{goto}", "--val-data", "{test}", "--out", "{x}"], "test"),
        ("il-val-is-train", [*IL, "--data", "{goto}", "--val-data", "{goto}", "--out", "{x}"], "shares"),
        ("ivd-val-is-train", [*IVD, "--data", "{goto}", "--val-data", "{goto}", "--out", "{x}"], "shares"),
        ("planner-val-is-train", [*PLANNER, "--data", "{goto}", "--val-data", "{goto}", "--out", "{x}"], "shares"),
        ("mix-with-itself", ["data", "mix", "{goto}", "{goto}", "--out", "{x}"], ""),
    ]:
        add("splits", name, args, needle=needle, setup=out_in_case)
    add("splits", "mix-with-test-then-train", mix_then_train, needle="test layouts")
    add("splits", "il-with-val-split", [*IL, "--data", "{goto}", "--val-data", "{val}", "--out", "{x}"], ok=True,
        setup=out_in_case)

    # markers and ownership: ucap replaces only what it wrote
    for name, args, needle in [
        ("evaluate-force-over-users-json", [*EVAL, "--expert", "--out", "{myjson}", "--force"], "not a ucap"),
        ("evaluate-over-users-json", [*EVAL, "--expert", "--out", "{myjson}"], "--force"),
        ("render-force-over-users-gif", ["render", "--level", "goto", "--expert", "--out", "{mine}/notes.txt",
                                         "--force"], "GIF"),
        ("sample-force-over-users-png", ["sample", "--planner", "{planner}", "--out", "{x}", "--force"], "PNG"),
        ("train-il-into-users-dir", [*IL, "--data", "{goto}", "--out", "{mine}"], "holds no ucap-il run"),
        ("train-il-resume-users-dir", [*IL, "--data", "{goto}", "--out", "{mine}", "--resume"], "holds no"),
        ("train-ivd-into-users-dir", [*IVD, "--data", "{goto}", "--out", "{mine}"], "holds no"),
        ("train-planner-into-users-dir", [*PLANNER, "--data", "{goto}", "--out", "{mine}"], "holds no"),
        ("train-dynamics-into-users-dir", ["train", "dynamics", "--data", "{goto}", "--out", "{mine}", "--quiet"],
         ""),
        ("train-il-into-an-ivd-run", [*IL, "--data", "{goto}", "--out", "{ivd}", "--resume"], ""),
        ("finetune-into-users-dir", ["finetune", "il", "--from", "{il}", "--data", "{goto}", "--agent", "standard",
                                     "--steps", "1", "--out", "{mine}", "--quiet"], "holds no"),
        ("reproduce-into-users-dir", ["reproduce", "table1", "--preset", "demo", "--out", "{mine}"],
         "not a ucap reproduce directory"),
        ("generate-into-users-dir", [*GEN, "--out", "{mine}"], ""),
        ("generate-over-a-dataset-of-another-config", [*GEN, "--out", "{goto}"], ""),
        ("mix-into-users-dir", ["data", "mix", "{goto}", "{wsad}", "--out", "{mine}"], ""),
        ("merge-into-users-dir", ["data", "merge", "{shard0}", "{shard1}", "--out", "{mine}"], ""),
        ("examples-into-users-dir", ["data", "examples", "--level", "goto", "--out", "{mine}"], ""),
        ("import-into-users-dir", ["data", "import", "--format", "minari", "{goto}", "--out", "{mine}"], ""),
        ("export-into-a-dataset", ["data", "export", "--format", "minari", "{goto}", "--out", "{wsad}"], ""),
        ("cache-export-into-users-dir", ["cache", "export", "{mine}", "{x}"], ""),
        ("train-il-out-is-the-data", [*IL, "--data", "{goto}", "--out", "{goto}"], "inside"),
        ("train-dynamics-out-inside-data", ["train", "dynamics", "--data", "{goto}", "--out", "{goto}/dyn",
                                            "--quiet"], "inside"),
        ("generate-inside-a-dataset", [*GEN, "--out", "{goto}/inner.zarr"], "inside"),
    ]:
        add("markers/ownership", name, args, needle=needle,
            setup=(lambda w, n: {"x": str(Path(w["mine"]) / "table1.md") if "sample" in n else
                                 str(case_dir(w, n) / "dest")}))
    add("markers/ownership", "train-il-out-inside-a-run", [*IL, "--data", "{goto}", "--out", "{il}/sub"], ok=True)
    add("markers/ownership", "export-into-a-new-dir", ["data", "export", "--format", "minari", "{goto}", "--out",
                                                       "{x}"], ok=True, setup=out_in_case)
    add("markers/ownership", "evaluate-force-over-its-report", [*EVAL, "--expert", "--out", "{x}/r.json",
                                                                "--force"], ok=True,
        setup=lambda w, n: (shutil.copy(w["report"], case_dir(w, n) / "r.json"), {"x": str(case_dir(w, n))})[-1])

    # locks: every writer takes its output's lock
    for name, args in [
        ("generate", [*GEN, "--out", "{x}"]), ("shard", [*GEN, "--shard", "0/2", "--out", "{x}"]),
        ("mix", ["data", "mix", "{goto}", "{wsad}", "--out", "{x}"]),
        ("merge", ["data", "merge", "{shard0}", "{shard1}", "--out", "{x}"]),
        ("examples", ["data", "examples", "--level", "goto", "--out", "{x}"]),
        ("train-il", [*IL, "--data", "{goto}", "--out", "{x}"]), ("train-ivd", [*IVD, "--data", "{goto}", "--out",
                                                                             "{x}"]),
        ("train-planner", [*PLANNER, "--data", "{goto}", "--out", "{x}"]),
        ("train-dynamics", ["train", "dynamics", "--data", "{goto}", "--out", "{x}", "--quiet"]),
        ("finetune", ["finetune", "il", "--from", "{il}", "--data", "{goto}", "--agent", "standard", "--steps", "1",
                      "--out", "{x}", "--quiet"]),
    ]:
        add("locks", f"{name}-held-by-a-live-process", args, needle=LOCKED, setup=hold_lock("out"))
    add("locks", "import-held-by-a-live-process", ["data", "import", "--format", "minari", "{y}", "--out", "{x}"],
        needle=LOCKED, setup=lambda w, n: {"y": minari_edited(lambda e: None)(w, n)["x"], **hold_lock("out")(w, n)})
    add("locks", "export-held-by-a-live-process", ["data", "export", "--format", "minari", "{goto}", "--out",
                                                   "{x}", "--id", "ucap/goto/out-v0"], needle=LOCKED,
        setup=lambda w, n: (hold_lock("ucap/goto/out-v0")(w, n), {"x": str(case_dir(w, n))})[-1])
    add("locks", "train-il-lock-of-another-host", [*IL, "--data", "{goto}", "--out", "{x}"], needle="on another-host",
        setup=hold_lock("out", pid=4242, host="another-host"))
    # by design a reproduce --out is shared by pipelines run together: each stage takes its own lock instead
    add("locks", "reproduce-write-only-beside-another", ["reproduce", "table1", "--preset", "demo", "--out", "{x}",
                                                         "--write-only"], ok=True, setup=hold_lock("out"))
    add("locks", "train-il-stale-lock-taken-over", [*IL, "--data", "{goto}", "--out", "{x}"], ok=True,
        setup=hold_lock("out", pid=_dead_pid()))
    add("locks", "generate-stale-lock-taken-over", [*GEN, "--out", "{x}"], ok=True, setup=hold_lock("out",
                                                                                                  pid=_dead_pid()))
    # the second is refused by the lock, or, where the first has finished, by the model it wrote
    add("locks", "two-dynamics-at-once", two_at_once(["train", "dynamics", "--data", "{goto}", "--quiet"]))
    add("locks", "two-generates-at-once", two_at_once([*GEN, "--episodes", "200", "--block-size", "20"]),
        needle=LOCKED)

    # what used to be tracebacks
    for name, args, setup in [
        ("data-is-a-file", [*IL, "--data", "{file}", "--out", "{x}"], out_in_case),
        ("data-missing", [*IL, "--data", "{root}/nothing.zarr", "--out", "{x}"], out_in_case),
        ("data-an-empty-dir", [*IL, "--data", "{x}", "--out", "{x}/run"], files()),
        ("data-a-run-dir", [*IL, "--data", "{il}", "--out", "{x}"], out_in_case),
        ("data-a-plain-zarr", [*IL, "--data", "{x}/plain.zarr", "--out", "{x}/run"], plain_zarr),
        ("planner-is-a-dataset", [*EVAL, "--planner", "{goto}", "--ivd", "{ivd}"], None),
        ("ivd-is-garbage", [*EVAL, "--oracle-planner", "--ivd", "{x}/best.pt"], files(best__pt="garbage")),
        ("policy-is-an-empty-dir", [*EVAL, "--policy", "{x}"], files()),
        ("policy-is-an-ivd", [*EVAL, "--policy", "{ivd}"], None),
        ("info-on-random-bytes", ["info", "{x}/x.pt"], files(x__pt="\x00\x01garbage")),
        ("info-on-an-empty-dir", ["info", "{x}"], files()),
        ("info-on-users-json", ["info", "{myjson}"], None),
        ("embodiments-missing-file", ["--embodiments", "{root}/none.toml", "agents"], None),
        ("embodiments-bad-toml", ["--embodiments", "{x}/a.toml", "agents"], files(a__toml="x = [")),
        ("embodiments-unknown-primitive", ["--embodiments", "{x}/a.toml", "agents"],
         files(a__toml='x = ["fly"]\n')),
        ("embodiments-bools", ["--embodiments", "{x}/a.json", "agents"], files(a__json='{"x": [true, false]}')),
        ("dynamics-string-ids", [*EVAL, "--planner", "{planner}", "--ivd", "{ivd}", "--dynamics-model", "{x}"],
         copy_of("dyn", edit_json("dynamics.json", lambda r: (r.pop("sha256"), r.pop("sealed"),
                                                               r["motion"][0].__setitem__(0, "x"))))),
        ("shard-json-string-numbers", ["data", "merge", "{x}", "{shard1}", "--out", "{x}.m"],
         copy_of("shard0", edit_json("shard.json", lambda r: (r.pop("sha256"), r.pop("sealed"),
                                                               r.update(shard=["0", "2"]))))),
        ("out-through-a-symlink-loop", [*GEN, "--out", "{x}"], loop),
        ("train-out-through-a-symlink-loop", [*IL, "--data", "{goto}", "--out", "{x}/run"], loop),
        ("out-name-too-long", [*GEN, "--out", "{x}/" + "n" * 300], files()),
        ("out-under-proc", [*GEN, "--out", "/proc/ucap-probe.zarr"], None),
        ("agent-unknown", [*GEN, "--agent", "moonwalker", "--out", "{x}"], out_in_case),
        ("agent-empty-definition", [*GEN, "--agent", "x=", "--out", "{x}"], out_in_case),
        ("level-unknown", ["expert", "--level", "goto-moon"], None),
        ("device-tpu", [*IL, "--data", "{goto}", "--out", "{x}", "--device", "tpu"], out_in_case),
        ("device-cuda-9", [*EVAL, "--planner", "{planner}", "--ivd", "{ivd}", "--device", "cuda:9"], None),
        ("full-disk-generate", full_disk([*GEN, "--episodes", "200", "--block-size", "20"]), None),
        ("full-disk-train-il", full_disk([*IL, "--data", "{goto}"]), None),
        ("full-disk-dynamics", full_disk(["train", "dynamics", "--data", "{goto}", "--quiet"]), None),
    ]:
        add("tracebacks", name, args, setup=setup)

    # leftovers: a refused or failed command leaves nothing
    for name, args, setup in [
        ("long-agent-name-ivds", [*IVD[:2], "--data", "{x}/long.zarr", "--agent", "all", "--out", "{x}/ivds",
                                  "--steps", "1", "--batch-size", "4", "--quiet"], long_agent),
        ("train-il-val-of-another-level", [*IL, "--data", "{goto}", "--val-data", "{gd}", "--out", "{x}"],
         out_in_case),
        ("dynamics-val-of-another-level", ["train", "dynamics", "--data", "{goto}", "--val-data", "{gd}", "--out",
                                           "{x}", "--quiet"], out_in_case),
        ("dynamics-empty-data", ["train", "dynamics", "--data", "", "--out", "{x}", "--quiet"], out_in_case),
        ("mix-of-another-grid", ["data", "mix", "{goto}", "{x}/large.zarr", "--out", "{x}/m.zarr"], large_grid),
        ("merge-one-shard-missing", ["data", "merge", "{shard0}", "--out", "{x}"], out_in_case),
        ("merge-a-shard-twice", ["data", "merge", "{shard0}", "{shard0}", "--out", "{x}"], out_in_case),
        ("import-a-dataset-not-minari", ["data", "import", "--format", "minari", "{goto}", "--out", "{x}"],
         out_in_case),
        ("examples-bad-agent", ["data", "examples", "--level", "goto", "--agent", "nope", "--out", "{x}"],
         out_in_case),
        ("sample-of-a-missing-planner", ["sample", "--planner", "{root}/none", "--out", "{x}.png"], out_in_case),
        ("render-of-a-missing-policy", ["render", "--level", "goto", "--policy", "{root}/none", "--out", "{x}.gif"],
         out_in_case),
        ("finetune-of-an-agent-not-in-data", ["finetune", "il", "--from", "{il}", "--data", "{goto}", "--agent",
                                              "wsad", "--steps", "1", "--out", "{x}", "--quiet"], out_in_case),
        ("ivd-agent-not-in-data", [*IVD[:2], "--data", "{goto}", "--agent", "wsad", "--steps", "1", "--out", "{x}",
                                   "--quiet"], out_in_case),
        ("reproduce-empty-train-agents", ["reproduce", "table1", "--preset", "demo", "--train-agents", "", "--out",
                                          "{x}"], out_in_case),
    ]:
        add("leftovers", name, args, setup=setup)

    # SIGTERM and Ctrl-C: one line, within seconds, nothing left
    term, intr = (signal.SIGTERM, 143, "ucap: terminated"), (signal.SIGINT, 130, "ucap: interrupted")
    for name, args, out, when, (sig, code, line) in [
        ("train-planner-term", [*PLANNER, "--data", "{goto}", "--out", "{cases}/sig-p/run", "--steps", "100000",
                                "--window", "8"], "{cases}/sig-p/run", "last", term),
        ("train-planner-term-early", [*PLANNER, "--data", "{goto}", "--out", "{cases}/sig-pe/run", "--steps",
                                      "100000"], "{cases}/sig-pe/run", 2.0, term),
        ("train-il-int", [*IL, "--data", "{goto}", "--out", "{cases}/sig-il/run", "--steps", "100000"],
         "{cases}/sig-il/run", "last", intr),
        ("generate-workers-term", [*GEN, "--episodes", "2000", "--block-size", "20", "--workers", "2", "--out",
                                   "{cases}/sig-g/d.zarr"], "{cases}/sig-g/d.zarr", "parts", term),
        ("generate-workers-int", [*GEN, "--episodes", "2000", "--block-size", "20", "--workers", "2", "--out",
                                  "{cases}/sig-gi/d.zarr"], "{cases}/sig-gi/d.zarr", "parts", intr),
        ("evaluate-term", [*EVAL, "--expert", "--episodes", "100000"], "{cases}/sig-e/x", 6.0, term),
        ("reproduce-term-early", ["reproduce", "table1", "--preset", "demo", "--workers", "2", "--out",
                                  "{cases}/sig-r1/run"], "{cases}/sig-r1/run", 8.0, term),
        ("reproduce-term", ["reproduce", "table1", "--preset", "demo", "--workers", "2", "--out",
                            "{cases}/sig-r2/run"], "{cases}/sig-r2/run", 25.0, term),
        ("reproduce-int", ["reproduce", "table1", "--preset", "demo", "--workers", "2", "--out",
                           "{cases}/sig-r3/run"], "{cases}/sig-r3/run", 25.0, intr),
    ]:
        add("SIGTERM", name, signal_case(args, out, when, sig, code, line), ok=True, passed="clear error")
    return C

