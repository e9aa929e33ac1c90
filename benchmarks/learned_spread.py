"""The spread over seeds of every learnt quantity the training tests assert.

Runs `fit(seed)` of tests/test_overfit.py (20 steps on a synthetic batch) or of
tests/test_real_fit.py (70 steps on 2 KITTI frames, 35-80 s a seed) once per seed, and
prints each quantity of the module's `measure()` per seed, its min and max, the bound from
the module's BOUNDS and whether every seed passes it. `--miswire` trains on targets
permuted across the positive anchors (the module's MISWIRES), which the checks must fail.
Seeds vary the initialisation key; `--axis images` (overfit only) varies the images'
noise instead, from the fixed key. Under the same XLA flags as the tests (conftest.py).

    .venv/bin/python benchmarks/learned_spread.py --test overfit --seeds 16,1,2,3,4,5,6,7
    .venv/bin/python benchmarks/learned_spread.py --test real_fit --seeds 16,1,2,3,4 \\
        --out /tmp/real_fit.json
    .venv/bin/python benchmarks/learned_spread.py --test overfit --miswire shuffle_boxes
"""

from __future__ import annotations

import argparse
import datetime
import importlib
import json
import operator
import subprocess
import sys
import time
from pathlib import Path

# tests/ is no package; conftest first: it sets the suite's XLA flags and cache before jax.
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import conftest  # noqa: E402, F401
import jax  # noqa: E402

COMPARE = {"<": operator.lt, ">": operator.gt, ">=": operator.ge, "<=": operator.le}


def cpu_info() -> dict:
    """lscpu's model name and whether it lists the flags that change CPU kernels."""
    try:
        text = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        text = ""
    fields = dict(line.split(":", 1) for line in text.splitlines() if ":" in line)
    flags = set(fields.get("Flags", "").split())
    return {"model": fields.get("Model name", "?").strip(),
            "avx512f": "avx512f" in flags, "avx512_bf16": "avx512_bf16" in flags,
            "amx": sorted(f for f in flags if f.startswith("amx"))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--test", choices=("overfit", "real_fit"), required=True)
    ap.add_argument("--seeds", default="16,1,2,3,4,5,6,7", help="comma-separated")
    ap.add_argument("--axis", choices=("init", "images"), default="init",
                    help="what the seed varies (images: overfit only)")
    ap.add_argument("--miswire", default=None, help="a MISWIRES key of the test module")
    ap.add_argument("--out", default=None, help="JSON file for the table")
    args = ap.parse_args()
    mod = importlib.import_module(f"test_{args.test}")
    if args.miswire is not None and args.miswire not in mod.MISWIRES:
        ap.error(f"--miswire: one of {sorted(mod.MISWIRES)}")
    if args.axis == "images" and args.test != "overfit":
        ap.error("--axis images: overfit only")
    seeds = [int(s) for s in args.seeds.split(",")]
    cpu = cpu_info()
    head = {"test": args.test, "axis": args.axis, "miswire": args.miswire, "cpu": cpu,
            "jax": jax.__version__, "backend": jax.default_backend(),
            "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")}
    print(json.dumps(head))

    rows = {}
    for seed in seeds:
        kw = {"image_seed": seed} if args.axis == "images" else {"seed": seed}
        t0 = time.perf_counter()
        q = mod.measure(mod.fit(miswire=args.miswire, **kw))
        rows[seed] = q
        print(f"seed {seed}: {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)

    names = list(mod.BOUNDS) + [k for k in rows[seeds[0]] if k not in mod.BOUNDS]
    width = max(len(n) for n in names)
    print(f"{'quantity':<{width}} " + " ".join(f"{s:>7}" for s in seeds)
          + "     min     max  bound     all pass")
    summary = {}
    for name in names:
        vals = [rows[s][name] for s in seeds]
        op, bound = mod.BOUNDS.get(name, (None, None))
        failed = [] if op is None else [s for s, v in zip(seeds, vals, strict=True)
                                        if not COMPARE[op](v, bound)]
        summary[name] = {"min": min(vals), "max": max(vals), "bound": [op, bound],
                         "failed_seeds": None if op is None else failed}
        bound_txt = "" if op is None else f"{op} {bound:g}"
        verdict = "" if op is None else "FAIL " + ",".join(map(str, failed)) if failed else "yes"
        print(f"{name:<{width}} " + " ".join(f"{v:7.3f}" for v in vals)
              + f" {min(vals):7.3f} {max(vals):7.3f}  {bound_txt:<9} {verdict}")
    if args.out:
        Path(args.out).write_text(json.dumps(
            {**head, "seeds": seeds, "rows": {str(s): rows[s] for s in seeds},
             "summary": summary}, indent=1))


if __name__ == "__main__":
    from distinajax.memory import restart_with_hugepages

    restart_with_hugepages()  # as train.py runs: XLA's buffers on transparent huge pages
    main()
