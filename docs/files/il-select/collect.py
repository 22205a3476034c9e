"""il-select.csv: IL weights picked by validation loss (the study's runs) against validation error, validation layouts.

    python collect.py RESULTS RUNS > il-select.csv
"""
import csv, json, sys
from pathlib import Path
E = Path(sys.argv[2]); ST = Path(sys.argv[1]) / "stages"  # the study's --out, and where the runs of il-ablations.md went
def budget(run):
    from ucap.core.runtime import run_budget
    b = run_budget(run, "ucap-il")
    return b["steps"], b["best_step"], b["cpu_minutes"]
rows = [
 ("30", "sa (standard)", "loss", ST / "il-def9c3cd6d07f65a", E / "sa-old.json"),
 ("30", "sa (standard)", "error", E / "sa-err-30", None),
 ("30", "union", "loss", ST / "il-8c0e3d64fc1dce0f", E / "union-old.json"),
 ("30", "union", "error", E / "union-err-30", E / "union-err.json"),
 ("30", "union", "fixed step 1,000", None, E / "union-1000.json"),
 ("30", "union", "fixed step 1,250 (loss run's last)", None, E / "union-1250.json"),
 ("100", "union", "loss", ST / "il-8bef8cf292bcb644", E / "union-old-100.json"),
 ("100", "union", "error", E / "union-err-100", E / "union-err-100.json"),
 ("100", "heads", "loss", ST / "il-2737968968123d24", E / "heads-old-100.json"),
 ("100", "heads", "error", E / "heads-err-100", E / "heads-err-100.json"),
]
w = csv.writer(sys.stdout)
w.writerow(["N", "variant", "picked by", "stopped at", "best step", "CPU-min", "val success", "episodes per agent", "agents"])
for n, v, by, run, ev in rows:
    stop, best, cpu = budget(run) if run else ("", "", "")
    if ev is None:  # the same weights as the loss run (same best step): its evaluation
        ev = E / "sa-old.json"
    d = json.loads(ev.read_text())
    eps = next(iter(d["results"].values()))["episodes"]
    w.writerow([n, v, by, stop, best, f"{cpu:.1f}" if cpu != "" else "", f"{d['aggregate']['mean_success_rate']:.3f}", eps, d["aggregate"]["agents"]])
