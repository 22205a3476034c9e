"""Hostile probe (issue 55): what a new user would try, counted per class and outcome. Not a test: it prints a
table, and the cases that did not end as they should, so that a regression is seen as a count.

    PYTHONPATH=src python benchmarks/hostile_probe.py [--only CLASS,...] [--list]

Each case is a command line (run through ``ucap.cli.main`` in this process, with an alarm for hangs), a library
call, or a process signalled from outside (SIGTERM, Ctrl-C, kill -9). Every case runs in one shared world (a goto
dataset and its splits, shards, a trained IL, IVD, planner and dynamics model, a report), snapshotted before
and after: a file of the world changed is data loss, a path left by a refused command a leftover. Outcomes:
clear error (one ``ucap: error:`` line, exit 1 or 2), valid and fine (a valid request that ran), silent or wrong
(a mistake accepted, a valid request refused, or an unclear message), traceback, leftover, hang, data loss.
The cases are in hostile_cases.py, what they are made of (running one, signalling one) in hostile_tools.py.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import io
import os
import shutil
import tempfile
import time
from collections import Counter
from pathlib import Path

from hostile_cases import cases
from hostile_tools import EVAL, IL, IVD, OUTCOMES, PLANNER, Case, Result, run_call, run_cli


# --- the world ------------------------------------------------------------------------------------

def build_world(root: Path) -> dict:
    from dataclasses import replace

    from ucap.cli import main
    from ucap.data.generate import GenerationConfig, generate
    from ucap.eval.evaluate import __name__ as _  # noqa: F401  (imported once, before the timing of the cases)

    goto = GenerationConfig("goto", "standard", 40, block_size=20)
    w = {"root": str(root), "cases": str(root / "cases")}
    (root / "cases").mkdir()
    w["goto"] = str(generate(goto, root / "goto.zarr", workers=1))
    w["test"] = str(generate(replace(goto, split="test", episodes=10, block_size=10), root / "test.zarr", workers=1))
    w["val"] = str(generate(replace(goto, split="val", episodes=10, block_size=10), root / "val.zarr", workers=1))
    w["gd"] = str(generate(replace(goto, level="goto-distractor", episodes=20, block_size=10), root / "gd.zarr",
                           workers=1))
    w["wsad"] = str(generate(replace(goto, agent="wsad", episodes=20, block_size=10), root / "wsad.zarr", workers=1))
    for i in range(2):
        w[f"shard{i}"] = str(generate(goto, root / f"shard-{i}", workers=1, shard=f"{i}/2"))
    for name, args in (("il", IL), ("ivd", IVD), ("planner", PLANNER)):
        w[name] = str(root / name)
        with contextlib.redirect_stderr(io.StringIO()):
            assert main([*args, "--data", w["goto"], "--out", w[name]]) == 0, name
    w["dyn"] = str(root / "dyn")
    assert main(["train", "dynamics", "--data", w["goto"], "--out", w["dyn"], "--quiet"]) == 0
    w["report"] = str(root / "report.json")
    with contextlib.redirect_stdout(io.StringIO()):
        assert main([*EVAL, "--expert", "--out", w["report"]]) == 0
    w["mine"] = str(root / "mine")
    Path(w["mine"]).mkdir()
    (Path(w["mine"]) / "notes.txt").write_text("my notes\n")
    (Path(w["mine"]) / "table1.md").write_text("my table\n")
    (Path(w["mine"]) / "config.json").write_text('{"level": "goto", "results": {}}\n')
    (Path(w["mine"]) / "stages").mkdir()
    w["myjson"] = str(root / "myreport.json")
    Path(w["myjson"]).write_text('{"level": "goto", "results": {"mine": 1}}')
    w["file"] = str(root / "a-file")
    Path(w["file"]).write_text("a regular file\n")
    return w


def snapshot(root: Path) -> dict[str, str]:
    files = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        if rel.startswith("cases/") or rel == "cases":
            continue
        if p.is_symlink() or p.is_dir():
            files[rel] = "dir"
        elif p.is_file():
            files[rel] = hashlib.sha1(p.read_bytes()).hexdigest()
    return files


# --- classification ---------------------------------------------------------------------------------

def classify(case: Case, result: Result, lost: list, left: list) -> tuple[str, str]:
    """The outcome of ``case`` and, where it is not as it should be, why."""
    if result.hang:
        return "hang", ""
    if lost:
        return "data loss", f"changed {lost[:4]}"
    if result.traceback or "Traceback (most recent call last)" in result.err:
        return "traceback", (result.traceback or result.err).strip().splitlines()[-1][:200]
    lines = [line for line in result.err.strip().splitlines() if not line.startswith("ucap: note:")]
    if case.ok:
        if result.code == 0 and not left:
            return case.passed, ""
        if result.code == 0:
            return "leftover", f"left {left[:4]}"
        return "silent or wrong", f"a valid request refused: {result.err.strip()[-300:]}"
    if result.code == 0:
        return "silent or wrong", f"accepted: {result.err.strip()[-200:]}"
    if left:
        return "leftover", f"left {left[:4]}"
    if (len(lines) == 1 and lines[0].startswith("ucap: error:") and case.needle in lines[0]
            and result.code in (1, 2)):
        return "clear error", ""
    return "silent or wrong", f"unclear: exit {result.code}, {result.err.strip()[-300:]!r}"


def run_case(case: Case, w: dict, root: Path) -> tuple[str, str]:
    before = snapshot(root)
    fill = dict(w)
    if case.setup:
        fill.update(case.setup(w, case.name))
    before_cases = {p for p in Path(w["cases"]).rglob("*")}
    if callable(case.run):
        try:
            result = run_call(case.run, fill, case.timeout)
        except Exception as error:  # raised by the probe's own checks
            result = Result(None, "", traceback=repr(error))
        if result.traceback and "Leftover(" in result.traceback:
            return "leftover", result.traceback[-300:]
        if result.traceback and "Unclear(" in result.traceback:
            return "silent or wrong", result.traceback[-300:]
    else:
        result = run_cli([a.format(**fill) for a in case.run], case.timeout)
    after = snapshot(root)
    lost = [p for p, digest in before.items() if after.get(p) != digest]
    new = [str(p) for p in Path(w["cases"]).rglob("*") if p not in before_cases]
    new += [p for p in after if p not in before]
    if case.ok:  # what a valid run wrote is its output; only stray locks and temporary files are left over
        new = [p for p in new if p.endswith((".lock", ".tmp"))]
    if callable(case.run) and not case.setup:  # it made its own directory, and checks what it leaves itself
        new = [p for p in new if not p.startswith(w["cases"])]
    outcome = classify(case, result, lost, new)
    for p in after:  # the world back as it was, for the next case
        if p not in before and (root / p).exists():
            (shutil.rmtree if (root / p).is_dir() and not (root / p).is_symlink() else os.unlink)(root / p)
    return outcome


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", help="comma list of classes to run")
    parser.add_argument("--name", help="run only the cases whose name holds this")
    parser.add_argument("--list", action="store_true")
    args = parser.parse_args()
    all_cases = cases()
    if args.only:
        all_cases = [c for c in all_cases if c.cls in args.only.split(",")]
    if args.name:
        all_cases = [c for c in all_cases if args.name in c.name]
    if args.list:
        for c in all_cases:
            print(f"{c.cls:24} {c.name}")
        print(len(all_cases), "cases")
        return
    import torch

    torch.set_num_threads(1)
    root = Path(tempfile.mkdtemp(prefix="ucap-hostile-"))
    started = time.time()
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            w = build_world(root)
        print(f"world built in {time.time() - started:.0f} s; {len(all_cases)} cases", flush=True)
        counts: dict[str, Counter] = {}
        bad = []
        for case in all_cases:
            t0 = time.time()
            outcome, why = run_case(case, w, root)
            counts.setdefault(case.cls, Counter())[outcome] += 1
            good = outcome in ("clear error", "valid and fine")
            print(f"{'  ' if good else '!!'} {case.cls:22} {case.name:44} {outcome:16} {time.time() - t0:5.1f} s"
                  + (f"  {why}" if why and not good else ""), flush=True)
            if not good:
                bad.append((case, outcome, why))
    finally:
        shutil.rmtree(root, ignore_errors=True)
    print()
    print("| class | " + " | ".join(OUTCOMES) + " | total |")
    print("|---" * (len(OUTCOMES) + 2) + "|")
    total = Counter()
    for cls, counter in counts.items():
        total.update(counter)
        print(f"| {cls} | " + " | ".join(str(counter[o]) for o in OUTCOMES) + f" | {sum(counter.values())} |")
    print("| **all** | " + " | ".join(str(total[o]) for o in OUTCOMES) + f" | {sum(total.values())} |")
    print(f"\n{sum(total.values())} cases in {time.time() - started:.0f} s; {len(bad)} not as they should be")


if __name__ == "__main__":
    main()
