"""Where inference time goes: backbone, + FPN, + heads (the full forward), + decode, + NMS.

Cumulative stages of the eval-mode DistinaNet, each jitted on its own and timed to
completion (median of --runs after warm-up); the difference of two stages is the cost of
what the later one adds. `torch_reference.py --parts` prints the same stages for PyTorch.

    .venv/bin/python benchmarks/profile_inference.py --depths 18 50 --canvas 320x1024
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from distinajax import config as config_lib
from distinajax.anchors import AnchorGenerator
from distinajax.commands import common
from distinajax.decode import make_decode_fn
from distinajax.inference.postprocess import to_detections
from distinajax.models import build_model
from distinajax.models.distinanet import COMPUTE_DTYPES
from distinajax.models.fpn import FPN
from distinajax.models.resnet import ResNet
from distinajax.runtime import RuntimeOptions


def _median(fn, runs: int) -> float:
    jax.block_until_ready(fn())
    ts = []
    for _ in range(runs):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def profile(depth: int, canvas: tuple[int, int], batch: int, runs: int,
            overrides: list[str], runtime: RuntimeOptions | None = None) -> dict:
    cfg = config_lib.apply_overrides(config_lib.replace(
        config_lib.Config(), model={"depth": depth}, data={"canvas": canvas}), overrides)
    mc = cfg.model
    dtype = COMPUTE_DTYPES[mc.dtype]
    model = build_model(mc, cfg.anchors.num_anchors)
    x = jnp.asarray(np.random.default_rng(0).normal(size=(batch, *canvas, 3)), jnp.float32)
    v = jax.jit(lambda k: model.init(k, x[:1], train=False))(jax.random.key(16))
    # Small random output kernels (a fresh init has zeros there), so decode/NMS get work.
    leaves, tree = jax.tree.flatten(v)
    keys = jax.random.split(jax.random.key(1), len(leaves))
    v = jax.tree.unflatten(tree, [0.01 * jax.random.normal(k, a.shape) if a.ndim > 1 and
                                  not np.any(a) else a for k, a in zip(keys, leaves, strict=True)])
    backbone = ResNet(depth=mc.depth, norm_kind=mc.norm, trainable_affine=mc.train_norm_affine,
                      groups=mc.group_norm_groups, zero_init_residual=mc.zero_init_residual,
                      dtype=dtype, width=mc.backbone_width)
    fpn = FPN(mc.levels, mc.fpn_channels, dtype)

    def sub(name):
        return {c: v[c][name] for c in v if name in v[c]}

    # Every stage compiles as predict.py's forward does (scheduler, kernel library).
    runtime = runtime or RuntimeOptions.from_env()
    jit = functools.partial(jax.jit, compiler_options=runtime.compiler_options("inference"))
    f_bb = jit(lambda x: backbone.apply(sub("backbone"), x, False))
    f_fpn = jit(lambda x: fpn.apply(sub("fpn"), backbone.apply(sub("backbone"), x, False)))
    f_full = jit(lambda x: model.apply(v, x, train=False))
    anchors = AnchorGenerator.from_config(cfg.anchors, mc.levels)(canvas)
    decode = make_decode_fn(anchors.boxes, anchors.levels, canvas,
                            pre_nms_topk=cfg.eval.pre_nms_topk)
    f_dec = jit(lambda x: decode(model.apply(v, x, train=False)))
    ec = cfg.eval

    def with_nms():
        dec = jax.device_get(f_dec(x))
        return to_detections(dec, np.ones(batch), np.tile(canvas, (batch, 1)),
                             score_threshold=ec.score_threshold, iou_threshold=ec.nms_iou,
                             max_detections=ec.max_detections)

    stages = {"backbone": lambda: f_bb(x), "+ FPN": lambda: f_fpn(x),
              "+ heads (forward)": lambda: f_full(x), "+ decode (device, to host)":
              lambda: jax.device_get(f_dec(x)), "+ NMS (host)": lambda: (with_nms(), 0)[1]}
    out = {}
    for name, fn in stages.items():
        out[name] = _median(fn, runs)
    return {"depth": depth, "canvas": f"{canvas[0]}x{canvas[1]}", "batch": batch,
            "cumulative_s": out, "load": os.getloadavg()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--depths", type=int, nargs="+", default=[18])
    p.add_argument("--canvas", default="320x1024")
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--runs", type=int, default=7)
    p.add_argument("--set", nargs="*", default=[], metavar="SECTION.KEY=VALUE")
    p.add_argument("--out", default="")
    common.add_runtime(p, cache=False)
    args = p.parse_args()
    canvas = tuple(int(s) for s in args.canvas.lower().split("x"))
    recs = []
    for d in args.depths:
        r = profile(d, canvas, args.batch, args.runs, args.set, common.runtime_options(args))
        recs.append(r)
        prev = 0.0
        print(f"JAX ResNet-{d} {r['canvas']} batch {args.batch} (load {r['load'][0]:.2f})")
        for name, t in r["cumulative_s"].items():
            print(f"  {name:28s} {t * 1e3:8.1f} ms  (stage {1e3 * (t - prev):7.1f} ms)")
            prev = t
    if args.out:
        with open(args.out, "w") as f:
            json.dump(recs, f, indent=1)


if __name__ == "__main__":
    from distinajax.memory import restart_with_hugepages

    restart_with_hugepages()  # as train.py runs: XLA's buffers on transparent huge pages
    main()
