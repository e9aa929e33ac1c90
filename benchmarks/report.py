"""One speed report: model (train step, inference), PyTorch side by side, input pipeline and
evaluation throughput, as Markdown and JSON.

Each part is its own script, run here one after another in a fresh process (so that one
part's memory and threads do not colour the next):

  bench_model.py      JAX train step / inference / compile / init / memory / FLOP/s
  torch_reference.py  the same architecture in PyTorch (optional: --torch-python PATH)
  bench_pipeline.py   samples/s of the grain input pipeline
  bench_eval.py       images/s of the evaluation path

    .venv/bin/python benchmarks/report.py --depths 18 50 101 --canvas 320x1024 --batch 1 \\
        --torch-python /tmp/torchvenv/bin/python --out-dir bench_report

Side by side with every dtype and PyTorch variant (the targets' rows): `--rounds N` runs the
JAX part and each `--torch-variants` entry (float32, bfloat16: autocast, -cl: channels_last)
N times, alternating (JAX, torch, JAX, torch ...), so a load change hits both sides; the
report gives per configuration the median over all timed steps of all rounds and the spread
of the per-round medians:

    .venv/bin/python benchmarks/report.py --depths 18 50 --canvas 320x1024 --batch 1 \
        --dtype float32 bfloat16 --conv-impl xla matmul_wgrad matmul auto --rounds 2 \
        --torch-variants float32 bfloat16-cl --torch-python /tmp/torchvenv/bin/python \
        --skip pipeline eval --out-dir bench_report

Where the time goes, per convolution: `--layers` times each convolution shape of the model
alone on both sides (forward, input gradient, weight gradient, and the inference forward)
and adds a table per configuration, sorted by the gap to PyTorch:

    .venv/bin/python benchmarks/report.py --depths 18 50 --canvas 320x1024 --batch 1 \
        --layers --skip model pipeline eval --torch-python /tmp/torchvenv/bin/python \
        --threads 2 --out-dir bench_report/layers

`--render-only` rebuilds report.md from the JSON files already in --out-dir. Compare only
numbers from one report: the machine's load moves every timing (each part records it).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent


def _run(cmd: list[str], log: Path) -> None:
    print("$ " + " ".join(cmd), flush=True)
    with log.open("w") as f:
        proc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, cwd=HERE.parent)
    if proc.returncode != 0:
        tail = log.read_text().splitlines()[-20:]
        raise SystemExit(f"{cmd[1]} failed ({proc.returncode}); last lines of {log}:\n"
                         + "\n".join(tail))


def _load(path: Path) -> Any:
    return json.loads(path.read_text()) if path.exists() else None


def _f(x: Any, spec: str = ".3f") -> str:
    return "–" if x is None else format(x, spec)


def _ratio(a: float | None, b: float | None) -> str:
    return "–" if not a or not b else f"{a / b:.2f}x"


TORCH_VARIANTS = ("float32", "float32-cl", "bfloat16", "bfloat16-cl")


def _torch_args(variant: str) -> list[str]:
    dtype, _, cl = variant.partition("-")
    return ["--dtype", dtype, *(["--channels-last"] if cl else [])]


def _pooled(files: list[Path], key_fn) -> dict[tuple, dict[str, list]]:
    """rows of several round files -> {key: {"train": [[round's runs], ...], "infer": ...}}."""
    pooled: dict[tuple, dict[str, list]] = {}
    for f in files:
        for r in json.loads(f.read_text()).get("rows", []):
            d = pooled.setdefault(key_fn(r), {"train": [], "infer": [], "rss": []})
            d["train"].append(r["train_runs"])
            if r.get("infer_runs"):
                d["infer"].append(r["infer_runs"])
            if r.get("process_peak_rss_mib") or r.get("peak_rss_mib"):
                d["rss"].append(r.get("process_peak_rss_mib") or r.get("peak_rss_mib"))
    return pooled


def _stat(rounds: list[list[float]]) -> tuple[float, float, float] | None:
    """(median of all runs, min and max of the per-round medians)."""
    if not rounds:
        return None
    meds = [statistics.median(r) for r in rounds]
    return statistics.median([t for r in rounds for t in r]), min(meds), max(meds)


def _cell(st: tuple[float, float, float] | None) -> str:
    return "–" if st is None else f"{st[0]:.3f} ({st[1]:.3f}–{st[2]:.3f})"


def render_rounds(out: Path) -> list[str]:
    """The side-by-side table of --rounds: every JAX (dtype, conv impl) against every torch
    variant, train and inference, ratios of the pooled medians."""
    jfiles = sorted(out.glob("model_r*.json"))
    if not jfiles:
        return []
    jax_rows = _pooled(jfiles, lambda r: (r["depth"], r["canvas"], r["batch"], r["dtype"],
                                          r["conv_impl"]))
    variants = sorted({f.name.split("_")[1] for f in out.glob("torch_*_r*.json")},
                      key=TORCH_VARIANTS.index)
    trows = {v: _pooled(sorted(out.glob(f"torch_{v}_r*.json")),
                        lambda r: (r["depth"], r["canvas"], r["batch"])) for v in variants}
    meta = json.loads(jfiles[0].read_text())["meta"]
    lines = ["## Side by side: every dtype against every PyTorch variant", "",
             f"{len({f.stem.split('_')[1] for f in jfiles})} round(s), JAX and PyTorch "
             "processes alternating; "
             f"{meta['cpu']}, {meta['cpus']} CPUs, jax {meta['jax']}. Seconds per step (per "
             "batch for inference): the median of all timed runs of all rounds, in brackets "
             "the lowest and highest per-round median. Ratios: JAX / PyTorch of the pooled "
             "medians (below 1: JAX faster). Peak RSS: the benchmark process's high-water "
             "mark (both JAX implementations share one process, so only the torch column "
             "is one model's).", ""]
    head = "| backbone | canvas | batch | dtype | conv impl | train s |"
    for v in variants:
        head += f" torch {v} train s | ratio |"
    head += " infer s |"
    for v in variants:
        head += f" torch {v} infer s | ratio |"
    for v in variants:
        head += f" torch {v} peak RSS MiB |"
    lines += [head, "|" + "---|" * (head.count("|") - 1)]
    for key, d in sorted(jax_rows.items(), key=lambda kv: tuple(map(str, kv[0]))):
        depth, canvas, batch, dtype, impl = key
        tr, inf = _stat(d["train"]), _stat(d["infer"])
        row = f"| ResNet-{depth} | {canvas} | {batch} | {dtype} | {impl} | {_cell(tr)} |"
        for v in variants:
            t = _stat(trows[v].get((depth, canvas, batch), {}).get("train", []))
            row += f" {_cell(t)} | {_ratio(tr and tr[0], t and t[0])} |"
        row += f" {_cell(inf)} |"
        for v in variants:
            t = _stat(trows[v].get((depth, canvas, batch), {}).get("infer", []))
            row += f" {_cell(t)} | {_ratio(inf and inf[0], t and t[0])} |"
        for v in variants:
            rss = trows[v].get((depth, canvas, batch), {}).get("rss", [])
            row += f" {_f(statistics.median(rss) if rss else None, '.0f')} |"
        lines.append(row)
    return [*lines, ""]


def _options(copts: dict | None) -> str:
    """{"train": {k: v}, "inference": {...}} -> "train `k=v`; inference `k=v`"."""
    if not copts:
        return "XLA's defaults"
    return "; ".join(f"{prog} " + (", ".join(f"`{k}={v!r}`" for k, v in (o or {}).items())
                                   or "none") for prog, o in copts.items())


# conv_impl -> bench_model's plan name (on CPU); "auto" tunes on the machine: per pass the
# form this very file measured fastest (_fastest_plan).
PLAN_KEY = {"rule": "measured"}


def _fastest_plan(e: dict) -> str:
    """fwd/dx/dw/infer: per pass the form with the lowest time in one `--layers` row."""
    def best(part: str) -> str:
        times = {k[len(part) + 1:-3]: v for k, v in e.items()
                 if k.startswith(part + "_") and k.endswith("_ms")}
        # bench_model before 2026-12-20 timed no separate inference forward
        return min(times, key=times.get) if times else best("fwd")
    return "/".join(best(p) for p in ("fwd", "dx", "dw", "infer"))


def _canvas(text: str) -> tuple[int, int]:
    h, w = text.lower().split("x")
    return int(h), int(w)


def _passes(ms: tuple[float, float, float], dx_on: bool) -> str:
    """fwd / dx / dw in ms, dx as "–" where it never runs (the image's gradient)."""
    return " / ".join("–" if i == 1 and not dx_on else f"{v:.1f}" for i, v in enumerate(ms))


def render_layers(out: Path, impl: str = "auto") -> list[str]:
    """Per convolution shape (from layers.json of `bench_model.py --layers`, and
    torch_layers.json of `torch_reference.py --layers-from`): the passes in the forms
    `impl`'s plan runs against PyTorch's, times their uses per step, sorted by the train
    step's gap."""
    jl = _load(out / "layers.json")
    if not jl or not jl.get("layers"):
        return []
    tl = _load(out / "torch_layers.json") or {"layers": []}
    plan_key = PLAN_KEY.get(impl, impl)
    lines = []
    for grp in jl["layers"]:
        key = ("depth", "canvas", "batch", "dtype")
        tgrp = next((g for g in tl["layers"] if tuple(g.get(k, "float32") for k in key)
                     == tuple(grp.get(k, "float32") for k in key)), None)
        trows = {(tuple(r["x"]), r["k"], r["cout"], r["s"], r["p"]): r
                 for r in (tgrp or {}).get("rows", [])}
        table = []
        tot = dict.fromkeys(("jt", "tt", "ji", "ti"), 0.0)
        have_torch = True
        for e in grp["layers"]:
            plan = _fastest_plan(e) if impl == "auto" else e[f"{plan_key}_plan"]
            fwd, dx, dw, inf = plan.split("/")
            # the stem's input gradient (the image's) never runs in a step: left out
            dx_on = e.get("dx_needed", tuple(e["x"][1:3]) != _canvas(grp["canvas"]))
            j = (e[f"fwd_{fwd}_ms"], e[f"dx_{dx}_ms"] if dx_on else 0.0, e[f"dw_{dw}_ms"])
            # bench_model before 2026-12-20 timed no separate inference forward
            ji = e.get(f"infer_{inf}_ms", e[f"fwd_{inf}_ms"])
            t = trows.get((tuple(e["x"]), e["k"], e["cout"], e["s"], e["p"]))
            n = e["count"]
            tt = None if t is None else (t["fwd_ms"], t["dx_ms"] if dx_on else 0.0,
                                         t["dw_ms"])
            have_torch &= tt is not None
            tot["jt"] += sum(j) * n
            tot["ji"] += ji * n
            if tt:
                tot["tt"] += sum(tt) * n
                tot["ti"] += tt[0] * n
            gap = None if tt is None else (sum(j) - sum(tt)) * n
            table.append((gap if gap is not None else sum(j) * n, (
                f"| {tuple(e['x'])} | {e['k']}x{e['k']} s{e['s']} | {e['cout']} | {n} | "
                f"{plan} | " + _passes(j, dx_on) + " | "
                + ("–" if tt is None else _passes(tt, dx_on)) + " | "
                f"{sum(j) * n:.1f} | {_f(tt and sum(tt) * n, '.1f')} | {_f(gap, '+.1f')} | "
                f"{ji * n:.1f} | {_f(tt and tt[0] * n, '.1f')} | "
                f"{_f(tt and (ji - tt[0]) * n, '+.1f')} |")))
        table.sort(key=lambda r: -r[0])
        tm = (tl.get("meta") or {})
        lines += [f"## Per convolution: where the time goes (ResNet-{grp['depth']}, "
                  f"{grp['canvas']}, batch {grp['batch']}, {grp['dtype']})", "",
                  "Each convolution shape of the model alone, medians in ms. JAX runs the "
                  + ("fastest form measured per pass (what `conv_impl=auto` tunes to; "
                     if impl == "auto" else f"forms of `conv_impl={impl}`'s plan (")
                  + "fwd/dx/dw/inference forward: xla = lax's, im2col / taps / ctaps / gcol / "
                  "s2d = products), fwd/dx/dw compiled as the train "
                  "step is, the inference forward as predict's forward is (compiler options: "
                  f"{_options(grp.get('compiler_options'))}). PyTorch: "
                  "`torch.nn.functional.conv2d` "
                  "and `torch.nn.grad.conv2d_input` / `conv2d_weight`, "
                  f"{tm.get('threads', '?')} threads"
                  + (", channels_last" if tm.get("channels_last") else ", NCHW") + ". "
                  "\"x uses\" is per step (the heads run once per pyramid level); the stem's input "
                  "gradient (the image's) runs in no step and is left out. Sorted by "
                  "the train gap (JAX - PyTorch, fwd + dx + dw, x uses). A whole step is not "
                  "the sum: kernels overlap on the cores and the step has other work; compare "
                  "these totals with each other, and the step times above with the step times.",
                  "",
                  "| input (B, H, W, Cin) | kernel | Cout | uses | plan | JAX fwd / dx / dw | "
                  "torch fwd / dx / dw | JAX train x uses | torch x uses | train gap | JAX "
                  "infer x uses | torch fwd x uses | infer gap |", "|" + "---|" * 13]
        lines += [row for _, row in table]
        lines.append(
            f"| **total** | | | | | | | **{tot['jt']:.0f}** | "
            f"**{_f(tot['tt'] if have_torch else None, '.0f')}** | "
            f"**{_f(tot['jt'] - tot['tt'] if have_torch else None, '+.0f')}** | "
            f"**{tot['ji']:.0f}** | **{_f(tot['ti'] if have_torch else None, '.0f')}** | "
            f"**{_f(tot['ji'] - tot['ti'] if have_torch else None, '+.0f')}** |")
        if have_torch and tot["tt"]:
            lines += ["", f"Convolutions alone, JAX / PyTorch: train {tot['jt'] / tot['tt']:.2f}x"
                      f", inference forward {tot['ji'] / tot['ti']:.2f}x."]
        elif not tgrp:
            lines += ["", "No PyTorch side (run with --torch-python)."]
        lines += ["", "What was tried to close these gaps, with the measurements: "
                  "docs/performance.md, \"What was tried\".", ""]
    return lines


def render(out: Path) -> str:
    model, torch = _load(out / "model.json"), _load(out / "torch.json")
    pipe, ev = _load(out / "pipeline.json"), _load(out / "eval.json")
    lines: list[str] = ["# distinajax speed report", ""]
    if model:
        m = model["meta"]
        peak = m.get("peak_gflop_s", {})
        ident = m.get("cpu_identity") or {}
        flags = " ".join(ident.get("flags", [])) or "flags not recorded"
        fam = f"family {ident['family']} model {ident['model_id']}, " if ident.get("family") \
            else ""
        lines += [f"- machine: {m['cpu']} ({fam}{flags}), {m['cpus']} CPUs ({m['device']}); "
                  f"jax {m['jax']}",
                  f"- date: {m['date']}; load (1/5/15 min) {m['load_start']} -> "
                  f"{m.get('load_end')}",
                  f"- float32 peak (4096^3 matmul, best of 5): "
                  f"{_f(peak.get('float32'), '.0f')} GFLOP/s",
                  f"- command: `{m['command']}`"]
    if torch:
        t = torch["meta"]
        lines += [f"- PyTorch side: torch {t['torch']}, torchvision {t['torchvision']}, "
                  f"{t['threads']} threads, OMP_WAIT_POLICY={t.get('omp_wait_policy')}; "
                  f"`{t['command']}`"]
    lines.append("")
    trows = {(r["depth"], r["canvas"], r["batch"]): r for r in (torch or {}).get("rows", [])}
    # Peak memory: a process that trains one model with one implementation (mem_*.json,
    # written by --memory) against the torch process's peak; bench_model's own rows hold
    # both implementations in one process, so their RSS is not comparable.
    mem = {}
    for f in sorted(out.glob("mem_*.json")):
        for r in json.loads(f.read_text())["rows"]:
            mem[(r["depth"], r["canvas"], r["batch"], r["conv_impl"])] = r.get("peak_rss_mib")
    if model and model.get("rows"):
        lines += ["## Train step and inference, against PyTorch", "",
                  "Medians after warm-up. Ratios are JAX / PyTorch (below 1: JAX faster). "
                  "Peak RSS: the whole process's high-water mark while it trains one model "
                  "(framework runtime included), JAX from a process with one implementation "
                  "(`--memory`), PyTorch from its benchmark process; XLA temp: the compiled "
                  "step's temporary buffers.", "",
                  "| backbone | canvas | batch | conv impl | train s | torch train s | train "
                  "ratio | infer s | torch infer s | infer ratio | peak RSS MiB | torch peak "
                  "RSS MiB | mem ratio | XLA temp MiB | img/s | compile s | init s | GFLOP/s "
                  "| % peak | load |",
                  "|" + "---|" * 20]
        for r in model["rows"]:
            tr = trows.get((r["depth"], r["canvas"], r["batch"]), {})
            pk = mem.get((r["depth"], r["canvas"], r["batch"], r["conv_impl"]))
            tpk = tr.get("process_peak_rss_mib")
            xm = (r.get("xla_memory") or {}).get("temp_mib")
            lines.append(
                f"| ResNet-{r['depth']} | {r['canvas']} | {r['batch']} | {r['conv_impl']} | "
                f"{_f(r['train_s'])} | {_f(tr.get('train_s'))} | "
                f"{_ratio(r['train_s'], tr.get('train_s'))} | {_f(r.get('infer_s'))} | "
                f"{_f(tr.get('infer_s'))} | {_ratio(r.get('infer_s'), tr.get('infer_s'))} | "
                f"{_f(pk, '.0f')} | {_f(tpk, '.0f')} | {_ratio(pk, tpk)} | {_f(xm, '.0f')} | "
                f"{_f(r['train_img_s'], '.2f')} | {_f(r['compile_s'], '.1f')} | "
                f"{_f(r['init_s'], '.1f')} | {_f(r.get('achieved_gflop_s'), '.0f')} | "
                f"{_f(100 * r['share_of_peak'] if r.get('share_of_peak') else None, '.0f')} | "
                f"{r['load_before'][0]:.2f}/{r['load_after'][0]:.2f} |")
        if any("infer_forward_s" in r for r in model["rows"]):
            lines += ["", "### Where inference goes (s per batch)", "",
                      "| backbone | canvas | batch | conv impl | forward | decode (device, "
                      "to host) | NMS (host) | total (one jitted call) |", "|" + "---|" * 8]
            for r in model["rows"]:
                if "infer_forward_s" in r:
                    lines.append(
                        f"| ResNet-{r['depth']} | {r['canvas']} | {r['batch']} | "
                        f"{r['conv_impl']} | {_f(r['infer_forward_s'])} | "
                        f"{_f(r['infer_decode_s'])} | {_f(r['infer_nms_s'])} | "
                        f"{_f(r.get('infer_s'))} |")
        lines.append("")
    if pipe:
        need = max((r["train_img_s"] for r in (model or {}).get("rows", [])), default=None)
        lines += ["## Input pipeline", "",
                  f"Source: {pipe['source']}; canvas {pipe['canvas']}; batch {pipe['batch']}; "
                  f"load {pipe['load_start']} -> {pipe['load_end']}.", "",
                  "| workers | samples/s | start-up s | vs fastest train step above |",
                  "|---|---|---|---|"]
        for t in pipe["throughput"]:
            lines.append(f"| {t['workers']} | {t['samples_s']:.1f} | {t['startup_s']:.1f} | "
                         f"{_ratio(t['samples_s'], need)} |")
        lines += ["", "Per frame (ms): " + ", ".join(
            f"{k.removesuffix('_ms')} {v:.2f}" for k, v in pipe["per_frame"].items()), ""]
    if ev:
        lines += ["## Evaluation path", "",
                  f"ResNet-{ev['depth']}, canvas {ev['canvas']}, {ev['images']} images per "
                  f"path, {ev['device']}.", "",
                  "| path | images/s | ms/image | forward ms/image | post ms/image |",
                  "|---|---|---|---|---|"]
        n = ev["images"]
        for name, r in ev["paths"].items():
            lines.append(f"| {name} | {r['images_s']:.2f} | {r['ms_image']:.1f} | "
                         f"{1000 * r['forward'] / n:.1f} | {1000 * r['post'] / n:.1f} |")
        lines.append("")
    lines += render_rounds(out)
    lines += render_layers(out)
    text = "\n".join(lines) + "\n"
    (out / "report.md").write_text(text)
    return text


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--depths", nargs="+", default=["18", "50", "101"])
    p.add_argument("--canvas", nargs="+", default=["320x1024"])
    p.add_argument("--batch", nargs="+", default=["1"])
    p.add_argument("--conv-impl", nargs="+", default=["xla", "matmul_wgrad"])
    p.add_argument("--dtype", nargs="+", default=["float32"], choices=["float32", "bfloat16"],
                   help="model.dtype of the JAX side")
    p.add_argument("--rounds", type=int, default=0,
                   help="side-by-side rounds (JAX, then each torch variant, N times)")
    p.add_argument("--torch-variants", nargs="+", default=["float32"], choices=TORCH_VARIANTS)
    p.add_argument("--runs", default="5")
    p.add_argument("--torch-python", default="", help="a Python with torch + torchvision")
    p.add_argument("--threads", default=str(os.cpu_count()), help="PyTorch threads")
    p.add_argument("--omp-wait-policy", default="ACTIVE", choices=["ACTIVE", "PASSIVE"])
    p.add_argument("--skip", nargs="*", default=[], choices=["model", "pipeline", "eval"])
    p.add_argument("--eval-canvas", default="160x512")
    p.add_argument("--out-dir", default="bench_report")
    p.add_argument("--memory", action="store_true",
                   help="also one process per depth and implementation for peak memory")
    p.add_argument("--layers", action="store_true",
                   help="also each convolution shape alone, JAX (bench_model.py --layers) "
                        "and PyTorch (torch_reference.py --layers-from): where the time goes; "
                        "in each --dtype (PyTorch: tensors of that dtype)")
    p.add_argument("--layers-channels-last", action="store_true",
                   help="PyTorch's side of --layers in channels_last (its fast path for "
                        "bfloat16 on CPU; the bfloat16-cl variant's layout)")
    p.add_argument("--render-only", action="store_true")
    args = p.parse_args()
    out = Path(args.out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    py = sys.executable
    if not args.render_only:
        grid = ["--depths", *args.depths, "--canvas", *args.canvas, "--batch", *args.batch,
                "--runs", args.runs]
        for i in range(args.rounds):
            _run([py, str(HERE / "bench_model.py"), *grid, "--conv-impl", *args.conv_impl,
                  "--dtype", *args.dtype, "--out", str(out / f"model_r{i}.json")],
                 out / f"model_r{i}.log")
            if not args.torch_python:
                continue
            for v in args.torch_variants:
                _run([args.torch_python, str(HERE / "torch_reference.py"), *grid,
                      "--threads", args.threads, "--omp-wait-policy", args.omp_wait_policy,
                      *_torch_args(v), "--out", str(out / f"torch_{v}_r{i}.json")],
                     out / f"torch_{v}_r{i}.log")
        if "model" not in args.skip and not args.rounds:
            _run([py, str(HERE / "bench_model.py"), *grid, "--conv-impl", *args.conv_impl,
                  "--dtype", *args.dtype, "--out", str(out / "model.json")],
                 out / "model.log")
        if args.memory:
            for d in args.depths:
                for impl in args.conv_impl:
                    _run([py, str(HERE / "bench_model.py"), "--depths", d, "--canvas",
                          *args.canvas, "--batch", *args.batch, "--runs", "1", "--no-infer",
                          "--conv-impl", impl, "--out", str(out / f"mem_{d}_{impl}.json")],
                         out / f"mem_{d}_{impl}.log")
        if args.torch_python and not args.rounds and "model" not in args.skip:
            _run([args.torch_python, str(HERE / "torch_reference.py"), *grid,
                  "--threads", args.threads, "--omp-wait-policy", args.omp_wait_policy,
                  "--out", str(out / "torch.json")], out / "torch.log")
        if args.layers:
            _run([py, str(HERE / "bench_model.py"), "--layers", "--depths", *args.depths,
                  "--canvas", *args.canvas, "--batch", *args.batch, "--dtype", *args.dtype,
                  "--out", str(out / "layers.json")], out / "layers.log")
            if args.torch_python:
                _run([args.torch_python, str(HERE / "torch_reference.py"), "--layers-from",
                      str(out / "layers.json"), "--threads", args.threads,
                      "--omp-wait-policy", args.omp_wait_policy,
                      *(["--channels-last"] if args.layers_channels_last else []),
                      "--out", str(out / "torch_layers.json")], out / "torch_layers.log")
        if "pipeline" not in args.skip:
            _run([py, str(HERE / "bench_pipeline.py"), "--workers", "0", "2",
                  "--canvas", args.canvas[0], "--out", str(out / "pipeline.json")],
                 out / "pipeline.log")
        if "eval" not in args.skip:
            h, w = args.eval_canvas.lower().split("x")
            _run([py, str(HERE / "bench_eval.py"), "--depth", args.depths[0], "--canvas", h, w,
                  "--out", str(out / "eval.json")], out / "eval.log")
    print(render(out))


if __name__ == "__main__":
    main()
