"""One model per process: startup (cold and warm compilation cache) and peak memory of
training, for JAX and, beside it, for the PyTorch reference of the same shape.

For every (depth, canvas, batch, conv impl, remat) this starts a fresh Python process twice
against one new, empty persistent compilation cache (the `train.py` cache, pointed at a
temporary folder):

  run 1 (cold)  import, create_train_state (its init compile included), the train step's
                lower + compile, the first step, then --steps timed steps
  run 2 (warm)  the same with the cache that run 1 filled: what a restart of the same
                config costs

and records each phase's seconds and the process's peak RSS (ru_maxrss: the high-water mark
of the whole process, parameters, Adam's state, XLA's buffers and the runtime included). With
--torch-python the PyTorch reference trains the same shape alone in its own process, so the
peak RSS ratio is one model against one model.

    .venv/bin/python benchmarks/bench_process.py --depths 18 50 --canvas 320x1024 --batch 1 \
        --conv-impl auto --remat none all --torch-python /tmp/torchvenv/bin/python \
        --out bench_report/process.json
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
T_START = time.perf_counter()  # before the heavy imports: the child's import time


def _child(args: argparse.Namespace) -> dict[str, Any]:
    """One training process: every phase timed, peak RSS at the end."""
    import jax

    sys.path.insert(0, str(HERE))
    import bench_model  # the benchmark's model, batch and step, unchanged

    from distinajax import config as config_lib
    from distinajax.runtime import RuntimeOptions

    # train.py's cache, in the folder the parent set (JAX_COMPILATION_CACHE_DIR); the
    # compiler choices of the environment, as bench_model.Setup reads them
    RuntimeOptions.from_env().enable_compile_cache()
    rec: dict[str, Any] = {"import_s": time.perf_counter() - T_START}
    h, w = (int(v) for v in args.canvas.lower().split("x"))
    cfg = config_lib.replace(bench_model.base_config(args),
                             model={"depth": args.depth, "remat": args.remat},
                             data={"canvas": (h, w)}, train={"batch_size": args.batch})
    batch = jax.device_put(bench_model.synthetic_batch(cfg, args.batch))
    setup = bench_model.Setup(cfg, args.conv_impl, batch, infer=False, candidates=0)
    rec.update(init_s=setup.rec["init_s"], compile_s=setup.rec["compile_s"],
               xla_memory=setup.rec["xla_memory"])
    t0 = time.perf_counter()
    state, _ = setup.step(setup.state, batch)
    jax.block_until_ready(state)
    rec["first_step_s"] = time.perf_counter() - t0
    if not args.no_trim:  # as the training loop does after its first step
        from distinajax.memory import release_freed_memory

        rec["rss_before_trim_mib"] = _status_mib("VmRSS")
        release_freed_memory()
    rec["trimmed"] = not args.no_trim
    rec["to_first_step_done_s"] = time.perf_counter() - T_START
    # The process so far (compiles included), then the steps alone: the high-water mark is
    # reset to the current RSS before them (/proc/self/clear_refs).
    rec["process_peak_rss_mib"] = _status_mib("VmHWM")
    gc.collect()
    reset = bench_model.reset_peak_rss()
    rec["rss_before_steps_mib"] = _status_mib("VmRSS")
    times = []
    for _ in range(args.steps):
        t0 = time.perf_counter()
        state, _ = setup.step(state, batch)
        jax.block_until_ready(state)
        times.append(time.perf_counter() - t0)
    rec["step_runs"] = times
    rec["step_peak_rss_mib"] = _status_mib("VmHWM") if reset else None
    return rec


def _status_mib(field: str) -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"no {field} in /proc/self/status")


def _spawn(cmd: list[str], env: dict[str, str]) -> dict[str, Any]:
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=HERE.parent)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed (exit {proc.returncode}):\n"
                           f"{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}")
    for line in reversed(proc.stdout.splitlines()):
        if line.startswith("RESULT "):
            return json.loads(line[len("RESULT "):])
    raise RuntimeError(f"{' '.join(cmd)} printed no RESULT line:\n{proc.stdout[-2000:]}")


def _torch(args: argparse.Namespace, depth: int, canvas: str, batch: int) -> dict[str, Any]:
    """The PyTorch reference training this one shape alone: its process peak RSS."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "torch.json"
        proc = subprocess.run(
            [args.torch_python, str(HERE / "torch_reference.py"), "--depths", str(depth),
             "--canvas", canvas, "--batch", str(batch), "--runs", str(max(args.steps, 1)),
             "--no-infer", "--threads", str(args.threads), "--omp-wait-policy", "ACTIVE",
             "--out", str(out)], capture_output=True, text=True, cwd=HERE.parent)
        if proc.returncode != 0:  # recorded, and the JAX rows still come out
            err = (proc.stderr.strip().splitlines() or ["no output"])[-1]
            print(f"torch reference failed for ResNet-{depth} {canvas} batch {batch}: {err}",
                  file=sys.stderr)
            return {"error": err}
        row = json.loads(out.read_text())["rows"][0]
    return {"peak_rss_mib": row.get("process_peak_rss_mib"), "train_runs": row["train_runs"]}


def markdown(rows: list[dict[str, Any]]) -> str:
    head = ("| backbone | canvas | batch | conv impl | remat | cold: import / init / compile / "
            "first step s | to first step done s | warm: init / compile / first step s | "
            "to first step done s | step s (median) | process peak RSS MiB | step peak RSS "
            "MiB | XLA temp MiB | torch peak RSS MiB | ratio (step peak / torch) |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        c, wm = r["cold"], r["warm"]
        steps = sorted(c["step_runs"] + wm["step_runs"])
        med = steps[len(steps) // 2] if steps else float("nan")
        peak = max(c["process_peak_rss_mib"], wm["process_peak_rss_mib"])
        step_peaks = [x["step_peak_rss_mib"] for x in (c, wm) if x["step_peak_rss_mib"]]
        step_peak = max(step_peaks) if step_peaks else None
        tp = (r.get("torch") or {}).get("peak_rss_mib")
        lines.append(
            f"| ResNet-{r['depth']} | {r['canvas']} | {r['batch']} | {r['conv_impl']} | "
            f"{r['remat']} | {c['import_s']:.1f} / {c['init_s']:.1f} / {c['compile_s']:.1f} / "
            f"{c['first_step_s']:.1f} | {c['to_first_step_done_s']:.1f} | "
            f"{wm['init_s']:.1f} / {wm['compile_s']:.1f} / {wm['first_step_s']:.1f} | "
            f"{wm['to_first_step_done_s']:.1f} | {med:.3f} | {peak:.0f} | "
            f"{'–' if step_peak is None else f'{step_peak:.0f}'} | "
            f"{(c.get('xla_memory') or {}).get('temp_mib', float('nan')):.0f} | "
            f"{'–' if tp is None else f'{tp:.0f}'} | "
            f"{'–' if tp is None or step_peak is None else f'{step_peak / tp:.2f}x'} |")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--depths", type=int, nargs="+", default=[18])
    p.add_argument("--canvas", nargs="+", default=["320x1024"], help="HxW, each")
    p.add_argument("--batch", type=int, nargs="+", default=[1])
    p.add_argument("--conv-impl", nargs="+", default=["auto"])
    p.add_argument("--remat", nargs="+", default=["none"])
    p.add_argument("--steps", type=int, default=3, help="timed steps after the first")
    p.add_argument("--preset", default="", help="config preset or file (default: DistinaNet)")
    p.add_argument("--set", nargs="*", default=[], metavar="SECTION.KEY=VALUE")
    p.add_argument("--torch-python", default="", help="a Python with torch + torchvision")
    p.add_argument("--threads", type=int, default=os.cpu_count())
    p.add_argument("--out", default="", help="JSON file for all records")
    # one child process (internal)
    p.add_argument("--no-trim", action="store_true",
                   help="skip the loop's release_freed_memory after the first step (to "
                        "measure what it saves); create_train_state's own trim stays")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--depth", type=int, default=18, help=argparse.SUPPRESS)
    p.add_argument("--batch-size", type=int, default=1, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        args.canvas, args.conv_impl, args.remat = args.canvas[0], args.conv_impl[0], args.remat[0]
        args.batch = args.batch_size
        print("RESULT " + json.dumps(_child(args)), flush=True)
        return

    rows = []
    torch_cache: dict[tuple, dict[str, Any]] = {}
    for depth in args.depths:
        for canvas in args.canvas:
            for batch in args.batch:
                for impl in args.conv_impl:
                    for remat in args.remat:
                        row: dict[str, Any] = dict(depth=depth, canvas=canvas, batch=batch,
                                                   conv_impl=impl, remat=remat,
                                                   trim=not args.no_trim)
                        cmd = [sys.executable, __file__, "--child", "--depth", str(depth),
                               "--canvas", canvas, "--batch-size", str(batch), "--conv-impl",
                               impl, "--remat", remat, "--steps", str(args.steps),
                               *(["--no-trim"] if args.no_trim else []),
                               *(["--preset", args.preset] if args.preset else []),
                               *(["--set", *args.set] if args.set else [])]
                        with tempfile.TemporaryDirectory(prefix="jaxcache_") as cache:
                            env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": cache}
                            row["cold"] = _spawn(cmd, env)
                            row["cache_files"] = sum(1 for _ in Path(cache).rglob("*")
                                                     if _.is_file())
                            row["warm"] = _spawn(cmd, env)
                        key = (depth, canvas, batch)
                        if args.torch_python and key not in torch_cache:
                            torch_cache[key] = _torch(args, depth, canvas, batch)
                        row["torch"] = torch_cache.get(key)
                        rows.append(row)
                        print(markdown([row]).splitlines()[-1], flush=True)
    meta = {"cpus": os.cpu_count(), "load": os.getloadavg(), "argv": sys.argv,
            "when": time.strftime("%Y-%m-%d %H:%M:%S %Z")}
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    print(markdown(rows))


if __name__ == "__main__":
    from distinajax.memory import restart_with_hugepages

    restart_with_hugepages()  # as train.py runs: XLA's buffers on transparent huge pages
    main()
