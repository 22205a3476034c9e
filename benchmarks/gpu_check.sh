#!/usr/bin/env bash
# GPU check: does ucap train and evaluate on cuda, and how much faster than on this machine's CPU?
#
#   benchmarks/gpu_check.sh                 # on a machine with a GPU, after `make setup` (under 5 minutes)
#   DEVICE=cpu benchmarks/gpu_check.sh      # dry run of the whole script on the CPU (small sizes, minutes)
#
# From a fresh clone: generates a small dataset (one agent, goto-distractor), trains an IVD, trains the
# default planner STEPS steps on DEVICE and on cpu, evaluates each with the default inference on EPISODES
# test episodes (planner and IVD on that device), and prints training steps/s, evaluation episodes/s and
# the DEVICE/cpu ratios. Exits non-zero if DEVICE is cuda and torch sees no GPU.
#
# Settings (environment): DEVICE (cuda, cuda:N or cpu), STEPS, EPISODES, DATA_EPISODES, IVD_STEPS,
# BATCH_SIZE (default: the planner's), OUT (a new directory; default: a fresh temporary one), PYTHON.
set -euo pipefail
cd "$(dirname "$0")/.."

DEVICE=${DEVICE:-cuda}
if [ "$DEVICE" = cpu ]; then small=1; else small=0; fi
STEPS=${STEPS:-$([ $small = 1 ] && echo 10 || echo 300)}
EPISODES=${EPISODES:-$([ $small = 1 ] && echo 4 || echo 48)}
DATA_EPISODES=${DATA_EPISODES:-$([ $small = 1 ] && echo 100 || echo 600)}
IVD_STEPS=${IVD_STEPS:-$([ $small = 1 ] && echo 20 || echo 300)}
OUT=${OUT:-$(mktemp -d "${TMPDIR:-/tmp}/ucap-gpu-check.XXXXXX")}
if [ -z "${PYTHON:-}" ]; then
    if [ -x .venv/bin/python ]; then PYTHON=.venv/bin/python; else PYTHON=python3; fi
fi
batch=()
[ -n "${BATCH_SIZE:-}" ] && batch=(--batch-size "$BATCH_SIZE")
ucap() { "$PYTHON" -m ucap.cli "$@"; }
say() { printf '\n== %s (%s s)\n' "$1" "$SECONDS"; }

if [ "$DEVICE" != cpu ]; then
    if ! "$PYTHON" -c "import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)"; then
        "$PYTHON" -c "import torch; print(f'gpu_check: torch {torch.__version__} (CUDA build: '
                      f'{torch.version.cuda or \"none, a CPU build\"}) sees no CUDA GPU', flush=True)" >&2 || true
        echo "gpu_check: --device $DEVICE needs a GPU that torch can use (check nvidia-smi and the torch build);" \
             "DEVICE=cpu $0 dry-runs this script on the CPU" >&2
        exit 1
    fi
    "$PYTHON" -c "import torch; print('GPU:', torch.cuda.get_device_name(torch.device('$DEVICE')))"
fi
echo "device $DEVICE against cpu: $STEPS training steps, $EPISODES test episodes, $DATA_EPISODES training" \
     "episodes; output in $OUT"

say "datasets"
ucap data generate --level goto-distractor --agent standard --episodes "$DATA_EPISODES" --out "$OUT/train.zarr" --quiet
ucap data generate --level goto-distractor --agent standard --episodes 100 --split val --out "$OUT/val.zarr" --quiet

say "IVD on $DEVICE"
ucap train ivd --data "$OUT/train.zarr" --val-data "$OUT/val.zarr" --agent standard --out "$OUT/ivd" \
    --steps "$IVD_STEPS" --val-every "$IVD_STEPS" --ckpt-every "$IVD_STEPS" --device "$DEVICE" --quiet

run() {  # run NAME DEVICE: train the planner and evaluate it, both on DEVICE
    say "planner on $2"
    ucap train planner --data "$OUT/train.zarr" --val-data "$OUT/val.zarr" --out "$OUT/planner-$1" \
        --steps "$STEPS" --val-every "$STEPS" --ckpt-every "$STEPS" --device "$2" "${batch[@]}" --quiet
    say "evaluation on $2"
    ucap evaluate --level goto-distractor --agent standard --episodes "$EPISODES" --planner "$OUT/planner-$1" \
        --ivd "$OUT/ivd" --device "$2" --json --quiet --out "$OUT/eval-$1.json" > /dev/null
}
run device "$DEVICE"
run cpu cpu

say "results"
"$PYTHON" - "$OUT" "$DEVICE" <<'EOF'
import json
import sys
from pathlib import Path

out, device = Path(sys.argv[1]), sys.argv[2]


def measure(name):
    logs = [json.loads(line) for line in (out / f"planner-{name}" / "log.jsonl").read_text().splitlines()]
    train = [r["steps_per_s"] for r in logs if "steps_per_s" in r][-1]  # the loop only: no start-up
    report = json.loads((out / f"eval-{name}.json").read_text())
    episodes = sum(r["episodes"] for r in report["results"].values())
    success = report["aggregate"]["mean_success_rate"]
    return train, episodes / report["seconds"], success


rows = {f"{device} (device)": measure("device"), "cpu": measure("cpu")}
print(f"{'':<16} {'train steps/s':>14} {'eval episodes/s':>16} {'success':>8}")
for label, (train, evaluate, success) in rows.items():
    print(f"{label:<16} {train:>14.2f} {evaluate:>16.2f} {success:>8.3f}")
(dt, de, _), (ct, ce, _) = rows.values()
print(f"{device + '/cpu':<16} {dt / ct:>13.2f}x {de / ce:>15.2f}x")
EOF
echo "gpu_check: done in $SECONDS s"
