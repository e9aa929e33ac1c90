#!/usr/bin/env bash
# One GPU check in under 10 minutes, for a machine with one NVIDIA GPU and no network:
#   1. installs what the environment lacks (grain, ...) from wheelhouse/, offline, --no-deps,
#      then the project itself (pip install --no-index --find-links wheelhouse --no-deps -e .)
#   2. runs the fast tests (-m "not slow") on the GPU
#   3. times ResNet-18/50/101 at 320x1024 against PyTorch on the same GPU
#   4. writes report.json + report.md (and every stage's log) into the output folder
# Each stage has its own time limit; a stage that fails or runs out of time is recorded and
# the next one starts. Details: benchmarks/gpu_check.py (its docstring) and README.
#
#   bash benchmarks/gpu_check.sh [--cpu] [--out DIR] [--python PY] [run options...]
#
#   --cpu      rehearsal on the CPU with tiny sizes (ResNet-18, 96x320, 1-2 steps); no
#              install (the current environment is used), PyTorch skipped when absent
#   --out DIR  report folder (default: $OUT when set, else gpu_check_report/)
#   --python   the interpreter with jax, torch, ... (default: python3; with --cpu the
#              project's .venv when there is one)
# Other options go to `gpu_check.py run` (e.g. --depths 50 --budget-s 300 --tests none).
# Fill wheelhouse/ first, where there is network: bash benchmarks/fetch_wheels.sh
set -uo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$ROOT" || exit 1
MODE=gpu
OUTDIR=${OUT:-}
PY=""
EXTRA=()
while [ $# -gt 0 ]; do
    case "$1" in
        --cpu) MODE=cpu ;;
        --out) OUTDIR=$2; shift ;;
        --python) PY=$2; shift ;;
        -h|--help) sed -n '2,19p' "$0"; exit 0 ;;
        *) EXTRA+=("$1") ;;
    esac
    shift
done
OUTDIR=${OUTDIR:-$ROOT/gpu_check_report}
if [ -z "$PY" ]; then
    if [ "$MODE" = cpu ] && [ -x "$ROOT/.venv/bin/python" ]; then
        PY=$ROOT/.venv/bin/python
    else
        PY=python3
    fi
fi
mkdir -p "$OUTDIR"
# The project is importable from the checkout even if its editable install fails.
export PYTHONPATH="$ROOT${PYTHONPATH:+:$PYTHONPATH}"
START=$(date +%s)

# 1. offline install (60 s at most; pip --no-index only reads wheelhouse/)
if [ "$MODE" = cpu ]; then
    "$PY" benchmarks/gpu_check.py install --dry-run --out "$OUTDIR"
else
    timeout 60 "$PY" benchmarks/gpu_check.py install --wheelhouse "$ROOT/wheelhouse" \
        --out "$OUTDIR"
fi
INSTALL_RC=$?

# 2-4. tests, timings, report (their own budget, 520 s by default)
RUN=("$PY" benchmarks/gpu_check.py run --out "$OUTDIR" --install-rc "$INSTALL_RC")
[ "$MODE" = cpu ] && RUN+=(--cpu)
"${RUN[@]}" "${EXTRA[@]}"
RC=$?
echo "gpu_check: $(( $(date +%s) - START )) s in all; report in $OUTDIR (exit $RC)"
exit $RC
