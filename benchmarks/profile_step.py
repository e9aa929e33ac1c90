"""Where a train step's time goes: every XLA thunk of the compiled step, timed by the JAX
profiler, named by the model layer it came from, with its FLOPs and GFLOP/s.

It compiles the benchmark's train step (bench_model.Setup) with the optimised HLO dumped to a
temporary folder, traces --steps steps, and joins the trace's per-thunk events to the HLO:
each fusion's convolutions and dot products give its FLOPs and the layer (`op_name`
metadata) it belongs to. Printed: the totals per kind (forward convolutions and products,
backward ones, products inside scans, everything else) and the --top slowest thunks.

Thunks can run two at a time on two cores, so the per-thunk times add up to more than the
step; compare kinds with each other, not with the wall time. Under `--xla-ynnpack auto`
(the train step's convolutions off YNNPACK) and `off`, the convolutions lax runs are XLA's
own (Eigen) thunks, which return before their work is done: the trace shows them at a few
ms each (ResNet-18 320x1024, `off`: 47 ms of convolutions in a 4.3 s step), so for those
the table does not say where the time goes; the product forms are timed in full.

    .venv/bin/python benchmarks/profile_step.py --depth 18 --canvas 320x1024 --conv-impl auto
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
_SKIP = ("$", "Thunk", "Slinky", "PjRt", "Pjit", "Threadpool", "end: ")


def _prod(v) -> int:
    out = 1
    for x in v:
        out *= x
    return out


def _dims(shape: str) -> list[int]:
    m = re.search(r"\[([\d,]*)\]", shape)
    return [int(v) for v in m.group(1).split(",")] if m and m.group(1) else []


def parse_hlo(text: str) -> tuple[dict[str, dict[str, tuple[str, str]]],
                                  dict[str, tuple[str, str]]]:
    """-> ({computation: {instruction: (shape, line)}}, {instruction: (shape, line)})."""
    comps: dict[str, dict[str, tuple[str, str]]] = {}
    inst: dict[str, tuple[str, str]] = {}
    cur = None
    for line in text.splitlines():
        m = re.match(r"^(?:ENTRY )?%?([\w.\-]+) .*\{$", line)
        if m and not line.startswith(" "):
            cur = m.group(1)
            comps[cur] = {}
            continue
        m = re.match(r"\s*(?:ROOT )?%?([\w.\-]+) = (\w+\[[\d,]*\])\S* (.*)", line)
        if m and cur:
            comps[cur][m.group(1)] = inst[m.group(1)] = (m.group(2), line.strip())
    return comps, inst


def thunk_work(name: str, comps, inst) -> tuple[float, str, str]:
    """(FLOPs, layer, what) of one thunk: the convolutions and dots of the computation it
    calls (or of itself)."""
    shape0, line = inst.get(name, ("", ""))
    calls = re.search(r"calls=%?([\w.\-]+)", line)
    body = comps.get(calls.group(1), {}) if calls else {name: (shape0, line)}
    flops, what, layer, fallback = 0.0, [], "", ""
    for shape, ln in body.values():
        op = re.search(r"= \S+ ([\w\-]+)\(", ln)
        op = op.group(1) if op else ""
        opn = re.search(r'op_name="([^"]*)"', ln)
        if op not in ("dot", "convolution") or not shape:
            fallback = fallback or (opn.group(1) if opn else "")
            continue
        if opn and not layer:  # the layer of the fusion's product, not of its neighbours
            layer = opn.group(1)
        args = re.search(op + r"\(([^)]*)\)", ln).group(1).split(", ")
        a, b = (body.get(x.lstrip("%"), inst.get(x.lstrip("%"), ("", "")))[0]
                for x in args[:2])
        if op == "dot":
            cd = re.search(r"lhs_contracting_dims=\{([\d,]*)\}", ln)
            k = _prod(_dims(a)[int(i)] for i in cd.group(1).split(",")) if cd and a else 0
        else:
            labels = re.search(r"dim_labels=([\w>-]+)", ln).group(1)
            kl = labels.split("_")[1].split("->")[0]
            k = _prod(v for i, v in enumerate(_dims(b)) if kl[i] != "o") if b else 0
        flops += 2.0 * _prod(_dims(shape)) * k
        what.append(f"{op} {a}x{b}->{shape}")
    if not layer:
        opn = re.search(r'op_name="([^"]*)"', line)
        layer = opn.group(1) if opn else fallback
    return flops, layer.replace("jit(step)/", ""), " | ".join(what)


def kind_of(name: str, layer: str, what: str) -> str:
    if not what and not name.startswith("dot"):
        return "other (elementwise, norms, loss, copies)"
    if "/while/" in layer:
        return "products inside scans (per-tap forms)"
    return "backward convolutions / products" if "transpose(" in layer else \
        "forward convolutions / products"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--depth", type=int, default=18)
    p.add_argument("--canvas", default="320x1024")
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--conv-impl", default="auto")
    p.add_argument("--steps", type=int, default=2)
    p.add_argument("--top", type=int, default=30)
    p.add_argument("--preset", default="")
    p.add_argument("--set", nargs="*", default=[])
    p.add_argument("--out", default="", help="JSON with every thunk's record")
    from distinajax.commands import common

    common.add_runtime(p, cache=False)
    args = p.parse_args()
    runtime = common.runtime_options(args)
    dump = tempfile.mkdtemp(prefix="xla_dump_")
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + f" --xla_dump_to={dump} "
                               "--xla_dump_hlo_pass_re=NONE_ONLY_FINAL").strip()
    import jax  # after XLA_FLAGS

    sys.path.insert(0, str(HERE))
    import bench_model

    from distinajax import config as config_lib
    from distinajax import xla_options

    h, w = (int(v) for v in args.canvas.lower().split("x"))
    cfg = config_lib.replace(bench_model.base_config(args), model={"depth": args.depth},
                             data={"canvas": (h, w)}, train={"batch_size": args.batch})
    batch = jax.device_put(bench_model.synthetic_batch(cfg, args.batch))
    setup = bench_model.Setup(cfg, args.conv_impl, batch, infer=False, candidates=0,
                              runtime=runtime)
    for _ in range(2):
        jax.block_until_ready(setup.train_once())
    trace_dir = tempfile.mkdtemp(prefix="trace_")
    t0 = time.perf_counter()
    jax.profiler.start_trace(trace_dir)
    for _ in range(args.steps):
        jax.block_until_ready(setup.train_once())
    jax.profiler.stop_trace()
    wall = (time.perf_counter() - t0) / args.steps
    hlo_files = glob.glob(f"{dump}/*jit_step*cpu_after_optimizations.txt") or \
        glob.glob(f"{dump}/*jit_step*after_optimizations.txt")
    if not hlo_files:
        raise SystemExit(f"no optimised HLO of the step in {dump} (XLA_FLAGS ignored?)")
    comps, inst = parse_hlo(Path(max(hlo_files, key=os.path.getsize)).read_text())
    trace = sorted(glob.glob(f"{trace_dir}/**/*.trace.json.gz", recursive=True))[-1]
    dur: collections.Counter = collections.Counter()
    calls: collections.Counter = collections.Counter()
    with gzip.open(trace) as f:
        events = json.load(f)["traceEvents"]
    for e in events:
        if e.get("ph") == "X" and not e["name"].startswith(_SKIP):
            dur[e["name"]] += e["dur"] / 1e3 / args.steps
            calls[e["name"]] += 1 / args.steps
    rows = []
    for name, ms in dur.items():
        flops, layer, what = thunk_work(name, comps, inst)
        rows.append(dict(thunk=name, ms=ms, calls=calls[name], gflop=flops * calls[name] / 1e9,
                         layer=layer, what=what, kind=kind_of(name, layer, what)))
    total = sum(r["ms"] for r in rows)
    print(f"ResNet-{args.depth} {args.canvas} batch {args.batch} conv_impl={args.conv_impl}: "
          f"step {wall * 1e3:.0f} ms (traced), thunk time {total:.0f} ms per step")
    if xla_options.ynnpack_options(runtime.xla_ynnpack, "train") is not None:
        print(f"note: --xla-ynnpack {runtime.xla_ynnpack}: the convolutions lax runs (form "
              "`xla`) are XLA's own thunks, which return before their work is done: their "
              "time is missing below (see this script's docstring)")
    kinds: dict[str, list[float]] = collections.defaultdict(lambda: [0.0, 0.0])
    for r in rows:
        kinds[r["kind"]][0] += r["ms"]
        kinds[r["kind"]][1] += r["gflop"]
    print("| kind | ms per step | share | GFLOP | GFLOP/s |\n|---|---|---|---|---|")
    for k, (ms, gf) in sorted(kinds.items(), key=lambda kv: -kv[1][0]):
        rate = f"{gf / ms * 1e3:.0f}" if gf else "–"
        print(f"| {k} | {ms:.0f} | {100 * ms / total:.0f} % | {gf:.1f} | {rate} |")
    print(f"\nslowest {args.top} thunks:\n| ms | calls | GFLOP | GFLOP/s | layer | work |")
    print("|---|---|---|---|---|---|")
    for r in sorted(rows, key=lambda r: -r["ms"])[:args.top]:
        rate = f"{r['gflop'] / r['ms'] * 1e3:.0f}" if r["gflop"] else "–"
        print(f"| {r['ms']:.1f} | {r['calls']:.0f} | {r['gflop']:.2f} | {rate} | "
              f"{r['layer'][-70:]} | {r['what'][:90]} |")
    if args.out:
        Path(args.out).write_text(json.dumps({"wall_ms": wall * 1e3, "rows": rows}, indent=1))


if __name__ == "__main__":
    from distinajax.memory import restart_with_hugepages

    restart_with_hugepages()  # as train.py runs: XLA's buffers on transparent huge pages
    main()
