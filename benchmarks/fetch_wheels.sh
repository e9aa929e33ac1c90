#!/usr/bin/env bash
# Fills wheelhouse/ (git-ignored) with the wheels benchmarks/gpu_check.sh installs offline on
# the GPU machine: what that machine may lack (grain and its dependencies, matplotlib, the
# test tools, the editable install's setuptools, ...; `gpu_check.py wheel-list` says which,
# at the versions of this environment), for Linux x86_64 and each python version given.
# A package with a pure-python wheel gets that one wheel (it serves every version).
#
#   bash benchmarks/fetch_wheels.sh [3.11 3.12 ...]   # default: 3.11 3.12 (about 50 MB;
#                                                     # one version alone about 30 MB)
#
# Needs network and the project's venv (.venv, or $PYTHON) with the test extra installed.
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$ROOT"
PY=${PYTHON:-$ROOT/.venv/bin/python}
VERSIONS=("$@")
[ ${#VERSIONS[@]} -gt 0 ] || VERSIONS=(3.11 3.12)
mapfile -t PKGS < <("$PY" benchmarks/gpu_check.py wheel-list)
mkdir -p wheelhouse
download() { "$PY" -m pip download --quiet --disable-pip-version-check --no-deps \
    --only-binary=:all: --dest wheelhouse "$@" 2>/dev/null; }
pure() {  # one py3-none-any wheel that every version given accepts (requires-python)
    for v in "${VERSIONS[@]}"; do
        download --implementation py --abi none --platform any --python-version "$v" "$1" \
            || return 1
    done
}
for pkg in "${PKGS[@]}"; do
    if pure "$pkg"; then
        echo "$pkg: pure python"
        continue
    fi
    for v in "${VERSIONS[@]}"; do
        download --implementation cp --python-version "$v" \
            --platform manylinux2014_x86_64 --platform manylinux_2_17_x86_64 \
            --platform manylinux_2_27_x86_64 --platform manylinux_2_28_x86_64 "$pkg" \
            || { echo "no Linux x86_64 wheel of $pkg for python $v" >&2; exit 1; }
    done
    echo "$pkg: python ${VERSIONS[*]}"
done
du -sh wheelhouse
