"""Planners of the transfer study at N = 30 and 100: the kept weights (lowest validation loss) against the last
(where the plateau stopped), undistilled at the default 10 NFE, validation layouts, 128 episodes per agent.

    python planner_kept_vs_last.py RESULTS WORK > planner-kept-vs-last.csv

RESULTS: the transfer study's --out (its stages are read, never written); WORK: a new folder for the runs'
links and reports. The two subsets are the study's N = 30 and 100 (their stage keys at study-keys-3)."""
import json, os, subprocess, sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
ST = Path(sys.argv[1]) / "stages"; E = Path(sys.argv[2]); U = "ucap"
(E / "v2").mkdir(parents=True, exist_ok=True)
SUBSETS = {"subset-92e2bb7df47870b9": 30, "subset-74f19dbe03b3c32b": 100}
AGENTS = ["standard", "no_left", "no_right", "diagonal", "wsad", "dir8"]
ivds = {}
for d in ST.glob("ivd-*"):
    s = json.loads((d / "stage.json").read_text()); sub = Path(s["inputs"]["data"]).name
    if sub in SUBSETS: ivds[(sub, s["config"]["agent"])] = d
jobs = []
for d in sorted(ST.glob("planner-*")):
    s = json.loads((d / "stage.json").read_text()); sub = Path(s["inputs"]["data"]).name
    if sub not in SUBSETS: continue
    ds = s["config"]["dataset"]; agents = AGENTS if ds.startswith("pooled") else [ds.removesuffix("-train")]
    ivd = E / f"ivd-{SUBSETS[sub]}"; ivd.mkdir(exist_ok=True)
    for a in AGENTS:
        if not (ivd / a).exists(): os.symlink(ivds[(sub, a)], ivd / a)
    last = E / f"{d.name}-last"; last.mkdir(exist_ok=True)
    (last / "config.json").write_text((d / "config.json").read_text())
    if not (last / "best.pt").exists(): os.symlink(d / "last.pt", last / "best.pt")
    dyn_here = [x for x in ST.glob("dynamics-*") if Path(json.loads((x / "stage.json").read_text())["inputs"].get("data", "")).name == sub
                and json.loads((x / "stage.json").read_text())["config"]["dataset"] == ds][0]  # the planner's own data
    for tag, p in (("best", d), ("last", last)):
        jobs.append((SUBSETS[sub], ds, tag, s["result"]["best_step"], s["result"]["steps"],
                     [U, "evaluate", "--level", "goto-distractor", "--agent", ",".join(agents), "--planner", str(p), "--ivd", str(ivd),
                      "--dynamics-model", str(dyn_here), "--split", "val", "--episodes", "128", "--out", str(E / "v2" / f"{d.name}-{tag}.json"), "--quiet", "--force"]))
def run(job):
    n, ds, tag, best, steps, cmd = job
    out = Path(cmd[cmd.index("--out") + 1])
    if not out.exists():
        subprocess.run(cmd, env={**os.environ, "OMP_NUM_THREADS": "1"}, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True)
    r = json.loads(out.read_text())["aggregate"]["mean_success_rate"]
    return n, ds, tag, best if tag == "best" else steps, round(r, 3)
with ThreadPoolExecutor(2) as pool:
    for row in pool.map(run, jobs): print(*row, sep=",", flush=True)
