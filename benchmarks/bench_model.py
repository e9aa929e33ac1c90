"""Train-step and inference speed of the full DistinaNet, per backbone, canvas, batch and
convolution implementation (XLA's gradients vs `models.conv_impl`'s matmul weight gradient).

For every (depth, canvas, batch, dtype) it builds the model once per `--conv-impl` (the
config's `model.conv_impl`: the same parameter tree, only the convolution nn.Conv runs
differs), then measures:

  init      create_train_state (its own compile included)
  compile   lower + compile of make_train_step's step
  train     median over --runs of one step (state donated, block_until_ready), after warm-up;
            the implementations alternate run by run, so load changes hit both
  infer     forward (train=False) + device decode (make_decode_fn) + host NMS (to_detections)
  memory    process peak RSS during the timed steps of that implementation (the high-water
            mark is reset before them through /proc/self/clear_refs) and its rise over the
            RSS before them (with several --conv-impl in one process, glibc may keep one's
            freed heap and hide the next one's peak: bench_process.py measures one model per
            process); XLA's memory_analysis of the compiled step (arguments, outputs,
            temporaries)
  flops     cost_analysis()['flops'] of the compiled step (of the first --conv-impl for all:
            a scan body counts once there); achieved FLOP/s as a share of the peak: the best
            of 5 timings of a 4096x4096 float32 matmul (bfloat16 too with --dtype bfloat16),
            at the start and the end of the run, the better one

Synthetic batch: normal-noise images with 3 boxes per image. One config is cheap; a full
sweep is --depths 18 50 101 --canvas 320x1024 160x512 --batch 1 8. `--layers` instead times
every convolution shape of the model alone: forward, input gradient and weight gradient
compiled as the train step is, and the forward alone compiled as predict's forward is (with
`--xla-ynnpack auto`, without YNNPACK), in every form (xla, im2col, taps). The runtime flags
(--xla-scheduler, --xla-ynnpack, else their environment variables) apply as in train.py.

    .venv/bin/python benchmarks/bench_model.py --depths 18 50 --canvas 320x1024 --batch 1 \
        --out /tmp/bench_model.json
"""

from __future__ import annotations

import argparse
import datetime as dt
import gc
import json
import os
import platform
import resource
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

# glibc's allocator runs as train.py and the PyTorch reference run it (its defaults). Until
# 2026-12-20 this script re-executed itself with MALLOC_MMAP_THRESHOLD_=1048576, so that every
# freed buffer went back to the OS at once: then each step faulted in 2.5 GiB of fresh pages
# (632k minor faults against 115k) and ran 17-50 % slower than the same step in train.py's
# process (docs/performance.md, "The benchmark's allocator"). Set the variable yourself to
# measure that way; `meta.malloc_env` records it.
MALLOC_ENV = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_ARENA_MAX",
              "MALLOC_TOP_PAD_", "GLIBC_TUNABLES")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from distinajax import config as config_lib  # noqa: E402
from distinajax import xla_options  # noqa: E402
from distinajax.anchors import AnchorGenerator  # noqa: E402
from distinajax.commands import common  # noqa: E402
from distinajax.decode import make_decode_fn  # noqa: E402
from distinajax.hardware import cpu_identity  # noqa: E402
from distinajax.inference.postprocess import to_detections  # noqa: E402
from distinajax.losses import make_detection_loss  # noqa: E402
from distinajax.matching import Matcher  # noqa: E402
from distinajax.models import conv_impl  # noqa: E402
from distinajax.optim import make_optimizer  # noqa: E402
from distinajax.runs.state import create_train_state  # noqa: E402
from distinajax.runtime import RuntimeOptions  # noqa: E402
from distinajax.training.train_step import make_train_step  # noqa: E402

IMPLS = tuple(conv_impl.CONV_GENERAL_DILATED)  # ("xla", "matmul_wgrad", "matmul", "measured")


# ----------------------------------------------------------------------------- helpers
def _median_time(fn: Callable[[], Any], runs: int, warmup: int = 1) -> list[float]:
    for _ in range(warmup):
        jax.block_until_ready(fn())
    ts = []
    for _ in range(runs):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    return ts


def measure_peak(n: int = 4096, runs: int = 5, dtype: Any = jnp.float32) -> float:
    """FLOP/s of an n x n x n matmul, float32 accumulation: the best of `runs` (a peak; on
    a shared machine the median mostly measures the neighbours)."""
    k1, k2 = jax.random.split(jax.random.key(0))
    a = jax.random.normal(k1, (n, n), jnp.float32).astype(dtype)
    b = jax.random.normal(k2, (n, n), jnp.float32).astype(dtype)
    f = jax.jit(lambda a, b: jnp.dot(a, b, preferred_element_type=jnp.float32))
    ts = _median_time(lambda: f(a, b), runs)
    return 2.0 * n**3 / min(ts)


def malloc_env() -> dict[str, str]:
    """The glibc allocator settings of this process's environment (MALLOC_ENV that are set)."""
    return {k: os.environ[k] for k in MALLOC_ENV if k in os.environ}


def rss_mib() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def reset_peak_rss() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def parse_options(items: list[str]) -> dict[str, Any]:
    """["key=value", ...] -> compiler options (true/false and numbers converted)."""
    out: dict[str, Any] = {}
    for item in items:
        k, v = item.split("=", 1)
        low = v.lower()
        out[k] = (low == "true") if low in ("true", "false") else (
            int(v) if v.lstrip("-").isdigit() else v)
    return out


def loadavg() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def cost_flops(compiled) -> float | None:
    try:
        ca = compiled.cost_analysis()
    except Exception:  # noqa: BLE001 - not every backend has it
        return None
    if isinstance(ca, (list, tuple)):
        ca = ca[0] if ca else {}
    return float(ca.get("flops", 0.0)) if ca else None


def memory_stats(compiled) -> dict[str, float] | None:
    try:
        m = compiled.memory_analysis()
    except Exception:  # noqa: BLE001
        return None
    if m is None:
        return None
    mib = 1.0 / (1 << 20)
    out = {}
    for key in ("argument_size_in_bytes", "output_size_in_bytes", "alias_size_in_bytes",
                "temp_size_in_bytes", "generated_code_size_in_bytes"):
        if hasattr(m, key):
            out[key.replace("_size_in_bytes", "_mib")] = round(getattr(m, key) * mib, 1)
    return out


def synthetic_batch(cfg: config_lib.Config, batch: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    h, w = cfg.data.canvas
    m, mi = cfg.data.max_boxes, cfg.data.max_ignore
    bw = rng.uniform(0.03, 0.12, (batch, m)) * w
    bh = rng.uniform(0.08, 0.25, (batch, m)) * h
    x1, y1 = rng.uniform(0, 1, (batch, m)) * (w - bw), rng.uniform(0, 1, (batch, m)) * (h - bh)
    boxes = np.stack([x1, y1, x1 + bw, y1 + bh], -1).astype(np.float32)
    valid = np.zeros((batch, m), bool)
    valid[:, :3] = True
    return {
        "image": rng.normal(size=(batch, h, w, 3)).astype(np.float32),
        "boxes": boxes,
        "labels": rng.integers(0, cfg.model.num_classes, (batch, m)).astype(np.int32),
        "distances": rng.uniform(5, 60, (batch, m)).astype(np.float32),
        "box_valid": valid,
        "ignore_boxes": np.zeros((batch, mi, 4), np.float32),
        "ignore_valid": np.zeros((batch, mi), bool),
        "valid": np.ones((batch,), bool),
    }


# ----------------------------------------------------------------------------- one config
def add_step_arguments(p: argparse.ArgumentParser, rounds: int = 10) -> None:
    """The arguments of the scripts that time train steps of one model in turns
    (bench_dtypes.py, bench_forms.py): depths, canvas, batch, rounds, preset, --set, --out."""
    p.add_argument("--depths", type=int, nargs="+", default=[18])
    p.add_argument("--canvas", default="320x1024", help="HxW")
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--rounds", type=int, default=rounds, help="timed steps per program")
    p.add_argument("--preset", default="", help="config preset or file (default: DistinaNet)")
    p.add_argument("--set", nargs="*", default=[], metavar="SECTION.KEY=VALUE")
    p.add_argument("--out", default="", help="JSON file for all records")


def step_meta() -> dict[str, Any]:
    """What such a script's JSON opens with: date, CPU (model, family, flags), jax, platform
    and command line."""
    from distinajax.hardware import describe_cpu

    return {"date": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
            "cpu": describe_cpu(), "cpu_identity": cpu_identity(), "jax": jax.__version__,
            "platform": platform.platform(), "argv": sys.argv}


def run_depths(args: argparse.Namespace, bench: Callable[[int], dict[str, Any]],
               describe: Callable[[dict[str, Any]], str]) -> None:
    """Such a script's main loop: the CPU and jax, then `bench(depth)` for each --depths with
    its `describe(record)` line, and all records under `step_meta()` in --out."""
    meta = step_meta()
    print(f"{meta['cpu']}, jax {meta['jax']}")
    records = []
    for depth in args.depths:
        records.append(bench(depth))
        print(describe(records[-1]), flush=True)
    if args.out:
        Path(args.out).write_text(json.dumps({"meta": meta, "records": records}, indent=1))


def time_alternating(setups: dict[str, Any], rounds: int) -> tuple[dict[str, list[float]],
                                                                     list[list[float]]]:
    """Train steps of several compiled `Setup`s in turns (a, b, b, a, ...) after two warm-up
    steps each, so that a load change moves all alike -> (seconds per step by name, the load
    average before and after)."""
    for s in setups.values():
        for _ in range(2):
            jax.block_until_ready(s.train_once())
    names = tuple(setups)
    times: dict[str, list[float]] = {n: [] for n in names}
    load0 = loadavg()
    for r in range(rounds):
        for n in names if r % 2 == 0 else names[::-1]:
            t0 = time.perf_counter()
            jax.block_until_ready(setups[n].train_once())
            times[n].append(time.perf_counter() - t0)
    return times, [load0, loadavg()]


def base_config(args) -> config_lib.Config:
    """The model under test: a preset (default: the full DistinaNet) plus `--set` changes;
    depth, canvas, batch and dtype then come from their own flags."""
    cfg = config_lib.load_preset(args.preset) if args.preset else config_lib.Config()
    return config_lib.apply_overrides(cfg, args.set)


class Setup:
    """Everything one implementation needs for its timed calls."""

    def __init__(self, cfg: config_lib.Config, impl: str, batch: dict[str, jax.Array],
                 infer: bool, candidates: int,
                 compiler_options: dict[str, Any] | None = None,
                 runtime: RuntimeOptions | None = None):
        runtime = runtime or RuntimeOptions.from_env()  # the compiler choices, as train.py's
        self.impl = impl
        self.compiler_options = compiler_options or None
        self.rec: dict[str, Any] = {"conv_impl": impl}
        cfg = config_lib.replace(cfg, model={"conv_impl": impl})
        tx, schedule = make_optimizer(cfg.optim, 1000)
        anchors = AnchorGenerator.from_config(cfg.anchors, cfg.model.levels)(cfg.data.canvas)
        t0 = time.perf_counter()
        model, state = create_train_state(cfg, tx, jax.random.key(16))
        jax.block_until_ready(state)
        self.rec["init_s"] = time.perf_counter() - t0
        step = make_train_step(model, tx, schedule, make_detection_loss(cfg.loss),
                               anchors.boxes, Matcher.from_config(cfg.anchors),
                               xla_scheduler=runtime.xla_scheduler,
                               xla_ynnpack=runtime.xla_ynnpack)
        self.rec["xla_scheduler"] = runtime.xla_scheduler
        self.rec["xla_ynnpack"] = runtime.xla_ynnpack
        # Inference compiles as predict.py's forward does (its scheduler and kernel library),
        # plus any --xla-option.
        infer_opts = runtime.compiler_options("inference", dtype=cfg.model.dtype)
        self.infer_options = {**(infer_opts or {}), **(self.compiler_options or {})} or None
        t0 = time.perf_counter()
        self.step = step.lower(state, batch).compile(compiler_options=self.compiler_options)
        self.rec["compile_s"] = time.perf_counter() - t0
        self.rec["flops"] = cost_flops(self.step)
        self.rec["xla_memory"] = memory_stats(self.step)
        self.infer = None
        self.state = state
        self.batch = batch
        # Inference is compiled after the train timings (build_infer): with its executables
        # already in the process, the same train step measured up to 30 % slower here.
        self._infer_args = (cfg, model, anchors, batch, candidates)

    def build_infer(self) -> None:
        cfg, model, anchors, batch, candidates = self._infer_args
        self._build_infer(cfg, model, self.state, anchors, batch, candidates)

    def _build_infer(self, cfg, model, state, anchors, batch, candidates):
        canvas = cfg.data.canvas
        decode = make_decode_fn(anchors.boxes, anchors.levels, canvas,
                                pre_nms_topk=cfg.eval.pre_nms_topk)
        # A fresh init has zero output kernels (every score at the prior): small random
        # weights instead, and one logit shift so that ~`candidates` scores per image pass
        # the threshold, loading NMS like a trained model.
        leaves, treedef = jax.tree.flatten(state.variables())
        keys = jax.random.split(jax.random.key(1), len(leaves))
        variables = jax.tree.unflatten(treedef, [
            0.01 * jax.random.normal(k, x.shape, x.dtype) if x.ndim > 1 and not np.any(x)
            else jnp.array(x, copy=True)  # the train step donates the state's buffers
            for k, x in zip(keys, leaves, strict=True)])
        fwd = jax.jit(lambda v, x: model.apply(v, x, train=False))
        logits = np.asarray(fwd(variables, batch["image"])["cls_logits"])
        logits = logits.reshape(logits.shape[0], -1)
        kth = np.sort(logits, axis=1)[:, -max(candidates, 1)]
        thr = cfg.eval.score_threshold
        shift = float(np.log(thr / (1 - thr)) - np.median(kth))

        def run(v, x):
            out = model.apply(v, x, train=False)
            return decode({**out, "cls_logits": out["cls_logits"] + shift})

        t0 = time.perf_counter()
        self._infer = jax.jit(run).lower(variables, batch["image"]).compile(
            compiler_options=self.infer_options)
        self.rec["infer_compile_s"] = time.perf_counter() - t0
        # The same work in three timed parts (for the profile of where inference goes).
        self._forward = jax.jit(lambda v, x: model.apply(v, x, train=False)).lower(
            variables, batch["image"]).compile(compiler_options=self.infer_options)
        out = self._forward(variables, batch["image"])
        self._decode = jax.jit(lambda out: decode(
            {**out, "cls_logits": out["cls_logits"] + shift})).lower(out).compile(
            compiler_options=self.infer_options)
        self._variables = variables
        n = batch["image"].shape[0]
        scale = canvas[1] / 1242.0  # KITTI-size originals
        self._scales = np.full(n, scale)
        self._sizes = np.tile([[375, 1242]], (n, 1))
        self._nms = dict(score_threshold=thr, iou_threshold=cfg.eval.nms_iou,
                         max_detections=cfg.eval.max_detections)
        self.infer = self._infer_once

    def _infer_once(self):
        dec = jax.device_get(self._infer(self._variables, self.batch["image"]))
        return to_detections(dec, self._scales, self._sizes, **self._nms)

    def infer_parts(self) -> tuple[float, float, float]:
        """(forward, device decode + transfer, host NMS) seconds of one inference."""
        t0 = time.perf_counter()
        out = jax.block_until_ready(self._forward(self._variables, self.batch["image"]))
        t1 = time.perf_counter()
        dec = jax.device_get(self._decode(out))
        t2 = time.perf_counter()
        to_detections(dec, self._scales, self._sizes, **self._nms)
        return t1 - t0, t2 - t1, time.perf_counter() - t2

    def train_once(self):
        self.state, metrics = self.step(self.state, self.batch)
        return metrics


def bench_config(depth: int, canvas: tuple[int, int], bsz: int, dtype: str, impls, args,
                 log) -> list[dict[str, Any]]:
    cfg = config_lib.replace(
        base_config(args),
        model={"depth": depth, "dtype": dtype},
        data={"canvas": canvas},
        train={"batch_size": bsz},
    )
    batch = jax.device_put(synthetic_batch(cfg, bsz))
    setups = []
    for impl in impls:
        log(f"  build {impl} ...")
        setups.append(Setup(cfg, impl, batch, not args.no_infer, args.candidates,
                            parse_options(args.xla_option), common.runtime_options(args)))
    # First step of each: the same loss from the same parameters (a cheap parity check).
    first = {s.impl: jax.device_get(s.train_once()) for s in setups}
    load0 = loadavg()
    times: dict[str, list[float]] = {s.impl: [] for s in setups}
    mem: dict[str, dict[str, float]] = {}
    # Warm-up and memory: each implementation alone, peak RSS reset before it.
    for s in setups:
        gc.collect()
        ok = reset_peak_rss()
        before = rss_mib()  # the high-water mark starts here
        for _ in range(args.warmup):
            jax.block_until_ready(s.train_once())
        mem[s.impl] = {"rss_before_mib": round(before, 1),
                       "peak_rss_mib": round(peak_rss_mib(), 1) if ok else None}
    for _ in range(args.runs):  # interleaved
        for s in setups:
            t0 = time.perf_counter()
            jax.block_until_ready(s.train_once())
            times[s.impl].append(time.perf_counter() - t0)
    infer_times: dict[str, list[float]] = {s.impl: [] for s in setups}
    if not args.no_infer:
        for s in setups:
            s.build_infer()
        for s in setups:
            for _ in range(args.warmup):
                s.infer()
        for _ in range(args.runs):
            for s in setups:
                t0 = time.perf_counter()
                s.infer()
                infer_times[s.impl].append(time.perf_counter() - t0)
        for s in setups:
            s.infer_parts()  # warm-up
            parts = np.array([s.infer_parts() for _ in range(args.runs)])
            s.rec.update(zip(("infer_forward_s", "infer_decode_s", "infer_nms_s"),
                             np.median(parts, axis=0).tolist(), strict=True))
    load1 = loadavg()
    rows = []
    base = None
    for s in setups:
        t = statistics.median(times[s.impl])
        rec = dict(s.rec)
        rec.update(
            depth=depth, canvas=f"{canvas[0]}x{canvas[1]}", batch=bsz, dtype=dtype,
            train_s=t, train_runs=times[s.impl], train_img_s=bsz / t,
            loss_first_step=float(first[s.impl]["loss"]),
            grad_norm_first_step=float(first[s.impl]["grad_norm"]),
            load_before=load0, load_after=load1, **mem[s.impl],
        )
        if rec["peak_rss_mib"] is not None:
            rec["step_rss_rise_mib"] = round(rec["peak_rss_mib"] - rec["rss_before_mib"], 1)
        if infer_times[s.impl]:
            ti = statistics.median(infer_times[s.impl])
            rec.update(infer_s=ti, infer_runs=infer_times[s.impl], infer_img_s=bsz / ti)
        if base is None:
            base = rec
        # The work is the same for every implementation, but cost_analysis counts a scan
        # (conv_impl's per-offset loop) body once: the FLOPs of the first implementation
        # listed (xla by default) are the step's FLOPs for all.
        model_flops = base.get("flops") or rec.get("flops")
        if model_flops:
            rec["gflop_per_step"] = model_flops / 1e9
            rec["achieved_gflop_s"] = model_flops / t / 1e9
        rec["train_speedup_vs_first"] = base["train_s"] / t
        rows.append(rec)
    del setups
    return rows


# ----------------------------------------------------------------------------- --layers
def _walk_convs(jaxpr, out: dict) -> None:
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "conv_general_dilated":
            lhs, rhs = (v.aval.shape for v in eqn.invars)
            pad = tuple(tuple(p) for p in eqn.params["padding"])
            key = (tuple(lhs), tuple(rhs), tuple(eqn.params["window_strides"]), pad)
            out[key] = out.get(key, 0) + 1
        for v in eqn.params.values():
            for sub in v if isinstance(v, (list, tuple)) else (v,):
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    _walk_convs(inner, out)


def collect_conv_shapes(cfg: config_lib.Config, bsz: int) -> list[dict[str, Any]]:
    """Every convolution of the model's forward pass at this canvas (from its jaxpr): input
    shape, kernel, stride, padding, and how often it occurs (heads run once per level)."""
    from distinajax.models import build_model

    model = build_model(cfg.model, cfg.anchors.num_anchors)
    x = jax.ShapeDtypeStruct((bsz, *cfg.data.canvas, 3), jnp.float32)
    variables = jax.eval_shape(lambda x: model.init(jax.random.key(0), x, train=False), x)
    jaxpr = jax.make_jaxpr(lambda v, x: model.apply(v, x, train=False))(variables, x)
    found: dict[tuple, int] = {}
    _walk_convs(jaxpr.jaxpr, found)
    image = (bsz, *cfg.data.canvas, 3)
    # dx_needed: no step takes the gradient of the image, so the stem's input gradient never
    # runs (timed all the same, left out of the totals)
    return [{"x": lhs, "k": rhs[0], "cout": rhs[3], "s": st[0], "p": pad[0][0], "count": n,
             "dx_needed": tuple(lhs) != image}
            for (lhs, rhs, st, pad), n in found.items()]


DIL = (1, 1)  # DistinaNet's convolutions have no kernel dilation
PLANNED = {"xla": lambda g: conv_impl.XLA_PLAN, "matmul_wgrad": conv_impl.wgrad_plan("auto"),
           "matmul": conv_impl.matmul_plan, "measured": conv_impl.measured_plan}


def bench_layers(depth: int, canvas: tuple[int, int], bsz: int, dtype: str, args, log):
    """Every convolution shape of the model alone: each pass (fwd, dx, dw) in every form
    (xla, im2col, taps), and the totals each conv_impl's plans give (times x occurrences)."""
    from distinajax.models import conv_matmul, winograd

    conv_matmul_forms = ("xla", *conv_matmul.FORMS)  # timed for every shape
    cfg = config_lib.replace(base_config(args), model={"depth": depth},
                             data={"canvas": canvas})
    shapes = collect_conv_shapes(cfg, bsz)
    extra = parse_options(args.xla_option)
    runtime = common.runtime_options(args)
    copts = {prog: {**(runtime.compiler_options(prog, dtype=dtype) or {}), **extra} or None
             for prog in xla_options.PROGRAMS}
    # Operands in the compute dtype, as nn.Conv's promote_dtype passes them.
    cdt = jnp.bfloat16 if dtype == "bfloat16" else jnp.float32
    rows = []
    tot = {impl: {"fwd": 0.0, "dx": 0.0, "dw": 0.0, "infer": 0.0} for impl in PLANNED}
    best = {"fwd": 0.0, "dx": 0.0, "dw": 0.0, "infer": 0.0}
    dn = conv_impl.DIMS
    for e in shapes:
        k = e["k"]
        x = jax.random.normal(jax.random.key(0), e["x"], cdt)
        w = jax.random.normal(jax.random.key(1), (k, k, e["x"][-1], e["cout"]), cdt)
        p = ((e["p"], e["p"]), (e["p"], e["p"]))
        st = (e["s"], e["s"])
        y_shape = jax.eval_shape(lambda x, w, st=st, p=p: jax.lax.conv_general_dilated(
            x, w, st, p, dimension_numbers=dn), x, w).shape
        g = jax.random.normal(jax.random.key(2), y_shape, cdt)
        flops = 2.0 * np.prod(y_shape) * k ** 2 * e["x"][-1]
        rec = dict(e, y=tuple(y_shape), gflop=flops / 1e9)

        def lax_conv(x, w, st=st, p=p):
            return jax.lax.conv_general_dilated(x, w, st, p, dimension_numbers=dn)

        fns = {
            ("fwd", "xla"): (jax.jit(lax_conv), (x, w)),
            ("dx", "xla"): (jax.jit(lambda x, w, g, c=lax_conv: jax.vjp(
                lambda a: c(a, w), x)[1](g)[0]), (x, w, g)),
            ("dw", "xla"): (jax.jit(lambda x, w, g, c=lax_conv: jax.vjp(
                lambda b: c(x, b), w)[1](g)[0]), (x, w, g)),
        }
        for form in conv_matmul.FORMS:
            fns["fwd", form] = (jax.jit(lambda x, w, f=form, st=st, p=p: conv_matmul.forward(
                x, w, st, p, DIL, None, f)), (x, w))
            fns["dx", form] = (jax.jit(lambda g, w, f=form, st=st, p=p, xs=x.shape:
                                       conv_matmul.input_grad(g, w, xs, st, p, DIL, None, f)),
                               (g, w))
        for form in conv_matmul.WEIGHT_GRAD_FORMS:
            fns["dw", form] = (jax.jit(lambda x, g, f=form, st=st, p=p, kk=(k, k):
                                       conv_matmul.weight_grad(x, g, kk, st, p, DIL, None, f)
                                       .astype(cdt)), (x, g))
        if st != (1, 1):  # lax's weight gradient at stride 1 after space-to-depth
            fns["dw", "s2d"] = (jax.jit(lambda x, w, g, st=st, p=p: conv_impl.weight_grad_s2d(
                x, g, w.shape[:2], st, p)), (x, w, g))
        else:  # one product over the shifts of the output gradient
            fns["dw", "gcol"] = (jax.jit(lambda x, w, g, p=p: conv_impl.weight_grad_gcol(
                x, g, w.shape[:2], p, DIL)), (x, w, g))
        if winograd.applies((k, k), st):  # Winograd F(2x2, 3x3), every pass
            fns["fwd", "wino"] = (jax.jit(lambda x, w, p=p: winograd.forward(x, w, p)), (x, w))
            fns["dx", "wino"] = (jax.jit(lambda g, w, p=p, xs=x.shape: winograd.input_grad(
                g, w, xs, p)), (g, w))
            fns["dw", "wino"] = (jax.jit(lambda x, g, p=p: winograd.weight_grad(x, g, p)
                                         .astype(cdt)), (x, g))
        # fwd / dx / dw compile as the train step does, "infer" (the forward alone) as
        # predict's forward does (--xla-scheduler / --xla-ynnpack), plus any --xla-option.
        for form in conv_impl.PASS_FORMS:
            if ("fwd", form) in fns:
                fns["infer", form] = fns["fwd", form]
        for (part, form), (f, ops) in fns.items():
            c = f.lower(*ops).compile(compiler_options=copts["inference" if part == "infer"
                                                              else "train"])
            t = statistics.median(_median_time(lambda c=c, ops=ops: c(*ops), args.layer_runs))
            rec[f"{part}_{form}_ms"] = 1e3 * t
        geo = conv_impl.Geometry(e["x"][0], tuple(e["x"][1:3]), (k, k), e["x"][-1], e["cout"],
                                 st, jnp.dtype(cdt).name)
        for impl, planner in PLANNED.items():
            plan = conv_impl.Plan(*planner(geo))
            rec[f"{impl}_plan"] = "/".join(plan.passes)  # fwd/dx/dw/inference forward
            for part, form in zip(("fwd", "dx", "dw", "infer"), plan.passes, strict=True):
                if part != "dx" or e["dx_needed"]:
                    tot[impl][part] += rec[f"{part}_{form}_ms"] / 1e3 * e["count"]
        for part in best:
            if part == "dx" and not e["dx_needed"]:
                continue
            best[part] += min(rec[f"{part}_{f}_ms"] for f in conv_impl.DW_FORMS
                              if f"{part}_{f}_ms" in rec) / 1e3 * e["count"]
        rows.append(rec)
        log(f"  {e['x']} k{k} s{e['s']} -> {e['cout']} x{e['count']} ({flops / 1e9:.2f} GFLOP)"
            + "".join(f"  {part} " + "/".join(f"{rec[f'{part}_{f}_ms']:.1f}"
                                             for f in conv_matmul_forms)
                      for part in ("fwd", "dx", "dw", "infer"))
            + "  ms (xla/im2col/taps)"
            + "".join(f", {part} {f} {rec[f'{part}_{f}_ms']:.1f}"
                      for part, f in (("dw", "ctaps"), ("dw", "s2d"), ("dw", "gcol"),
                                      ("fwd", "wino"), ("dx", "wino"), ("dw", "wino"))
                      if f"{part}_{f}_ms" in rec)
            + f"; measured plan {rec['measured_plan']}")
    tot["best_per_pass"] = best
    return rows, tot, copts


# ----------------------------------------------------------------------------- output
def markdown(rows: list[dict[str, Any]], peak: dict[str, float]) -> str:
    head = ("| backbone | canvas | batch | dtype | conv impl | train s/step | train img/s | "
            "speed-up | infer s | infer img/s | compile s | init s | peak RSS MiB | "
            "step RSS rise MiB | XLA temp MiB | GFLOP/step | GFLOP/s | % of peak | load |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    pk = peak.get("float32")
    for r in rows:
        xm = r.get("xla_memory") or {}
        share = (100 * r["achieved_gflop_s"] * 1e9 / pk) if pk and r.get("achieved_gflop_s") \
            else float("nan")
        lines.append(
            f"| ResNet-{r['depth']} | {r['canvas']} | {r['batch']} | {r['dtype']} | "
            f"{r['conv_impl']} | {r['train_s']:.3f} | {r['train_img_s']:.2f} | "
            f"{r['train_speedup_vs_first']:.2f}x | {r.get('infer_s', float('nan')):.3f} | "
            f"{r.get('infer_img_s', float('nan')):.2f} | {r['compile_s']:.1f} | "
            f"{r['init_s']:.1f} | {r.get('peak_rss_mib') or float('nan'):.0f} | "
            f"{r.get('step_rss_rise_mib', float('nan')):.0f} | "
            f"{xm.get('temp_mib', float('nan')):.0f} | {r.get('gflop_per_step', 0):.1f} | "
            f"{r.get('achieved_gflop_s', 0):.1f} | {share:.1f} | "
            f"{r['load_before'][0]:.2f}/{r['load_after'][0]:.2f} |")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--depths", type=int, nargs="+", default=[18])
    p.add_argument("--canvas", nargs="+", default=["320x1024"], help="HxW, each")
    p.add_argument("--batch", type=int, nargs="+", default=[1])
    p.add_argument("--conv-impl", nargs="+", default=["xla", "matmul_wgrad"],
                   choices=config_lib.CONV_IMPLS)
    p.add_argument("--dtype", nargs="+", default=["float32"], choices=config_lib.DTYPES)
    p.add_argument("--runs", type=int, default=5, help="timed steps per implementation (>= 5)")
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--no-infer", action="store_true", help="skip the inference timing")
    p.add_argument("--candidates", type=int, default=300,
                   help="(anchor, class) scores per image above the threshold, about")
    p.add_argument("--peak-n", type=int, default=4096, help="size of the peak matmul")
    p.add_argument("--layers", action="store_true",
                   help="time each conv shape alone (fwd / dx / dw) instead of the model")
    p.add_argument("--layer-runs", type=int, default=5)
    p.add_argument("--xla-option", nargs="*", default=[], metavar="KEY=VALUE",
                   help="XLA compiler options for the step, inference and --layers compiles, e.g. "
                        "xla_cpu_enable_concurrency_optimized_scheduler=false")
    p.add_argument("--preset", default="", help="config preset or file (default: DistinaNet)")
    p.add_argument("--set", nargs="*", default=[], metavar="SECTION.KEY=VALUE",
                   help="config changes, e.g. model.head_channels=64 model.norm=group")
    p.add_argument("--out", default="", help="JSON file for all records")
    p.add_argument("--platform", default="", help="jax platform (default: jax's default)")
    common.add_runtime(p, cache=False)
    args = p.parse_args()
    if args.platform:
        jax.config.update("jax_platforms", args.platform)

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    dev = jax.devices()[0]
    meta = {
        "date": dt.datetime.now().isoformat(timespec="seconds"),
        "command": " ".join([os.path.basename(sys.executable), *sys.argv]),
        "host": platform.node(),
        "cpu": _cpu_model(),
        "cpu_identity": cpu_identity(),  # family, model and the vector/matrix flags
        "cpus": os.cpu_count(),
        "device": f"{dev.platform} ({dev.device_kind})",
        "jax": jax.__version__,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "malloc_env": malloc_env(),
        "compiler_options": parse_options(args.xla_option),
        "load_start": loadavg(),
    }
    log(f"{meta['device']}, load {meta['load_start']}: measuring peak ...")
    peak = {"float32": measure_peak(args.peak_n)}
    if "bfloat16" in args.dtype:
        peak["bfloat16"] = measure_peak(args.peak_n, dtype=jnp.bfloat16)
    log("peak " + ", ".join(f"{k} {v / 1e9:.0f} GFLOP/s" for k, v in peak.items()))
    rows: list[dict[str, Any]] = []
    layer_out = []
    for depth in args.depths:
        for cv in args.canvas:
            h, w = (int(v) for v in cv.lower().split("x"))
            for bsz in args.batch:
                for dtype in args.dtype:
                    log(f"ResNet-{depth} {h}x{w} batch {bsz} {dtype} (load {loadavg()})")
                    if args.layers:
                        lrows, tot, copts = bench_layers(depth, (h, w), bsz, dtype, args,
                                                         log)
                        layer_out.append({"depth": depth, "canvas": cv, "batch": bsz,
                                          "dtype": dtype, "layers": lrows, "totals_s": tot,
                                          "compiler_options": copts, "load": loadavg()})
                        log(f"  totals (s, x occurrences): {json.dumps(tot)}")
                        continue
                    rows.extend(bench_config(depth, (h, w), bsz, dtype, args.conv_impl,
                                             args, log))
                    log(markdown(rows[-len(args.conv_impl):], peak))
    peak_start = peak["float32"]
    peak_end = measure_peak(args.peak_n)
    peak["float32"] = max(peak_start, peak_end)  # the share of peak uses the better one
    meta.update(load_end=loadavg(), peak_gflop_s={k: v / 1e9 for k, v in peak.items()},
                peak_start_float32_gflop_s=peak_start / 1e9,
                peak_end_float32_gflop_s=peak_end / 1e9)
    for r in rows:
        if r.get("achieved_gflop_s"):
            r["share_of_peak"] = r["achieved_gflop_s"] * 1e9 / peak["float32"]
    if rows:
        print(f"\n{meta['device']}, {meta['cpu']}, {meta['cpus']} CPUs, jax {meta['jax']}; "
              f"{meta['date']}; float32 peak ({args.peak_n}^3 matmul, best of 5) "
              f"{peak_start / 1e9:.0f} GFLOP/s at the start, {peak_end / 1e9:.0f} at the end; "
              f"load {meta['load_start']} -> {meta['load_end']}; median of {args.runs} steps; "
              f"speed-up vs the first implementation listed\n")
        print(markdown(rows, peak))
    if layer_out:
        for lo in layer_out:
            print(f"\nResNet-{lo['depth']} {lo['canvas']} batch {lo['batch']} {lo['dtype']}: "
                  "convolution time per step, s (each shape x its occurrences)")
            print("| impl | forward | input grad | weight grad | train total | inference "
                  "forward |\n|---|---|---|---|---|---|")
            for impl, t in lo["totals_s"].items():
                print(f"| {impl} | {t['fwd']:.3f} | {t['dx']:.3f} | {t['dw']:.3f} | "
                      f"{t['fwd'] + t['dx'] + t['dw']:.3f} | {t['infer']:.3f} |")
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"meta": meta, "rows": rows, "layers": layer_out}, f, indent=1,
                      default=str)
        log(f"wrote {args.out}")


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


if __name__ == "__main__":
    from distinajax.memory import restart_with_hugepages

    restart_with_hugepages()  # as train.py runs: XLA's buffers on transparent huge pages
    main()
