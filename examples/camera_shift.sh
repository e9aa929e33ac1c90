#!/usr/bin/env bash
# Camera shift experiment of model.camera_aware (configs/experiments/camera_aware.py,
# docs/results.md#camera-aware-distance): train the plain and the camera-aware model (and
# the camera-aware one with scale augmentation) on generated scenes with KITTI's P2, then
# evaluate each on the same 150 worlds (seed 17) rendered with the focal length x1, x0.6
# and x1.5, and print one table.
#
#   bash examples/camera_shift.sh            (PY=python to use another interpreter)
#
# Everything goes to cache/ and runs/camera/ (both git-ignored); a step whose output is
# there is skipped, so a rerun only does what is missing. The generator never writes into
# a folder it did not make.
set -euo pipefail
PY=${PY:-.venv/bin/python}
CFG=configs/experiments/camera_aware.py
SPLITS=cache/camera_splits
mkdir -p runs/camera "$SPLITS"

for k in 1.0 0.6 1.5; do
  $PY -m distinajax.data.synthetic --out "cache/camera_f$k" --frames 150 --seed 17 \
      --focal-scale "$k" > "cache/camera_f$k.log" && echo "cache/camera_f$k: ready"
done
# every frame of a test set is test data: one split folder for the three sets (same ids)
$PY - "$SPLITS" <<'PYEOF'
import sys
from pathlib import Path
ids = "".join(f"{i:06d}\n" for i in range(150))
for s in ("train", "val", "test"):
    (Path(sys.argv[1]) / f"{s}.txt").write_text(ids)
PYEOF

train() {  # $1 run name, then overrides
  local run=runs/camera/$1; shift
  if [ -f "$run/summary.json" ]; then echo "$run: trained"; return; fi
  /usr/bin/time -f "$run: %e s wall" $PY train.py --config "$CFG" --workdir "$run" --no-eval "$@"
}
train plain
train aware --set model.camera_aware=true
# scale augmentation, valid for distance only with camera_aware: focal x0.6..1 in training
train aware_jitter --set model.camera_aware=true --set data.scale_jitter=0.6,1.0

for run in plain aware aware_jitter; do
  for k in 1.0 0.6 1.5; do
    out=runs/camera/$run/eval_f$k
    [ -f "$out/results.json" ] && continue
    $PY evaluate.py --workdir "runs/camera/$run" --split test --data "cache/camera_f$k" \
        --set data.dataset=kitti --set data.split_dir="$SPLITS" --out "$out" > "$out.log"
  done
done

$PY - <<'PYEOF'
import json
from pathlib import Path


def mre_from(r, lo):
    """MRE over the matched objects with true distance >= lo m (per-bin means, weighted)."""
    bins = [b for b in r["by_distance_bin"] if b["lo"] >= lo and b["count"]]
    n = sum(b["count"] for b in bins)
    return sum(b["MRE"] * b["count"] for b in bins) / n, n


print("| model | focal | TPs | mAP | MAE (m) | MRE | MRE / in-domain | MRE >= 10 m (TPs) "
      "| pinhole MRE, same TPs |")
print("|---|---|---|---|---|---|---|---|---|")
for run in ("plain", "aware", "aware_jitter"):
    base = None
    for k in ("1.0", "0.6", "1.5"):
        path = Path(f"runs/camera/{run}/eval_f{k}/results.json")
        if not path.exists():
            continue
        r = json.loads(path.read_text())
        d, p = r["distance"]["pooled"], r["pinhole_baseline"]["distance"]["pooled"]
        base = base or d["MRE"]
        far, n_far = mre_from(r, 10.0)
        print(f"| {run} | x{k} | {d['count']} | {r['mAP']:.3f} | {d['MAE']:.2f} | "
              f"{d['MRE']:.3f} | {d['MRE'] / base:.2f} | {far:.3f} ({n_far}) | "
              f"{p['MRE']:.3f} |")
PYEOF
