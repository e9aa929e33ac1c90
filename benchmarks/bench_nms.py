"""The two NMS paths side by side: device (`distinajax.nms`) against host (OpenCV).

Every path starts from the network's outputs on the device, runs the decode
(`make_decode_fn`: top-`--topk` of the anchors of a `--canvas` canvas, `--classes`
classes) and ends with a list of `Detections` on the host: what evaluation and predict pay
per batch after the forward pass. (Timing from one decode output would flatter the host
path: a jax.Array caches its numpy copy, so a repeated device_get costs nothing.)

  decode        decode + device_get of its output only: the part both paths share
  device        decode + device NMS in one jit (`nms.with_device_nms`, label-masked IoU),
                device_get of the padded result, to_detections (mapping back only)
  host          decode, device_get, to_detections (cv2.dnn.NMSBoxesBatched per image)
  dev-offset    the device loop on boxes shifted by label * (max coordinate + 1) and one
                label: OpenCV's class-wise trick, here to compare its speed
  dev-perclass  the device loop once per class (vmap over classes) and a top-k merge

Score distributions (`--scores`):

  trained   like a trained detector: background logits ~ N(-9, 1); 12 objects per image
            (15-250 px wide); an anchor with IoU >= 0.5 to one scores sigmoid(8 IoU - 4 +
            N(0, 1)) in the object's class, one with IoU 0.3-0.5 sigmoid(N(-4, 1)), and
            both have box deltas aimed at the object (plus 5 % noise). About 650 of the top
            1000 pass the 0.05 threshold and NMS keeps about 12 per image.
  uniform   every logit ~ N(0, 2) and random deltas: nearly every candidate passes, NMS
            runs to `max_detections` (the worst case for both paths).

Each timing is the median of `--runs` calls after 2 warm-up calls; the paths alternate
call by call. The kept boxes of `device` and `host` are compared on every input.

    .venv/bin/python benchmarks/bench_nms.py --batch 1 8 --runs 30
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from distinajax.anchors import AnchorGenerator
from distinajax.boxes import BoxCoder, pairwise_iou_np
from distinajax.decode import make_decode_fn
from distinajax.inference.postprocess import to_detections
from distinajax.nms import apply_nms, nms_indices, with_device_nms


def trained_like_outputs(anchors: np.ndarray, canvas: tuple[int, int], batch: int,
                         classes: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Network outputs a trained detector might give (see the module docstring)."""
    h, w = canvas
    a = anchors.shape[0]
    logits = rng.normal(-9.0, 1.0, (batch, a, classes)).astype(np.float32)
    targets = np.repeat(anchors[None], batch, axis=0).astype(np.float32)
    for i in range(batch):
        bw = rng.uniform(15, 250, 12)
        bh = bw * rng.uniform(0.4, 1.2, 12)
        x1, y1 = rng.uniform(0, w - bw), rng.uniform(0, h - bh)
        objects = np.stack([x1, y1, x1 + bw, np.minimum(y1 + bh, h)], 1)
        iou = pairwise_iou_np(anchors, objects)  # [A, 12]
        best, which = iou.max(1), iou.argmax(1)
        label = rng.integers(0, classes, 12)[which]
        # IoU >= 0.5 (a training positive): confident; 0.3-0.5 (ignored in training): weak.
        hit, near = best >= 0.5, (best >= 0.3) & (best < 0.5)
        logits[i, hit, label[hit]] = 8.0 * best[hit] - 4.0 + rng.normal(0, 1, hit.sum())
        logits[i, near, label[near]] = rng.normal(-4.0, 1.0, near.sum())
        aimed = hit | near
        jitter = rng.normal(0, 0.05, (aimed.sum(), 4)) * bw[which[aimed], None]
        targets[i, aimed] = objects[which[aimed]] + jitter
    deltas = BoxCoder().encode(jnp.asarray(targets), jnp.asarray(anchors)[None])
    return {"cls_logits": logits, "box_deltas": np.asarray(deltas),
            "distance": rng.uniform(3, 80, (batch, a)).astype(np.float32)}


def uniform_outputs(anchors: np.ndarray, batch: int, classes: int,
                    rng: np.random.Generator) -> dict[str, np.ndarray]:
    a = anchors.shape[0]
    return {"cls_logits": rng.normal(0.0, 2.0, (batch, a, classes)).astype(np.float32),
            "box_deltas": rng.normal(0.0, 1.0, (batch, a, 4)).astype(np.float32),
            "distance": rng.uniform(3, 80, (batch, a)).astype(np.float32)}


def offset_nms_fn(nms_kw: dict) -> Callable:
    """OpenCV's class-wise trick on the device: shift boxes by label * (max + 1), one label."""
    @jax.jit
    def fn(decoded):
        boxes, labels = decoded["boxes"], decoded["labels"]
        shift = (jnp.max(boxes, axis=(1, 2), keepdims=True) + 1.0) * labels[..., None]
        # The originals ride along as extra keys, gathered by the same kept indices.
        out = apply_nms(dict(decoded, boxes=boxes + shift, labels=jnp.zeros_like(labels),
                             orig_boxes=boxes, orig_labels=labels), **nms_kw)
        out["boxes"], out["labels"] = out.pop("orig_boxes"), out.pop("orig_labels")
        return out
    return fn


def per_class_nms_fn(nms_kw: dict, classes: int) -> Callable:
    """One device loop per class (vmap), then the best D of the K * D kept by score."""
    d = nms_kw["max_detections"]

    @jax.jit
    def fn(decoded):
        def one(c):
            s = jnp.where(decoded["labels"] == c, decoded["scores"], -1.0)
            return nms_indices(decoded["boxes"], s, decoded["labels"], **nms_kw)

        idx, valid = jax.vmap(one)(jnp.arange(classes))  # [K, B, D]
        b = idx.shape[1]
        idx = jnp.transpose(idx, (1, 0, 2)).reshape(b, classes * d)
        valid = jnp.transpose(valid, (1, 0, 2)).reshape(b, classes * d)
        s = jnp.where(valid, jnp.take_along_axis(decoded["scores"], jnp.maximum(idx, 0), 1),
                      -jnp.inf)
        _, pick = jax.lax.top_k(s, d)
        keep = jnp.take_along_axis(idx, pick, 1)
        ok = jnp.take_along_axis(valid, pick, 1)
        out = {k: jnp.take_along_axis(v, jnp.maximum(keep, 0).reshape(
            keep.shape + (1,) * (v.ndim - 2)), 1) for k, v in decoded.items()}
        out["valid"] = ok
        return out
    return fn


def make_paths(outputs: dict, canvas: tuple[int, int], decode: Callable,
               device: dict[str, Callable], host_kw: dict) -> dict[str, Callable]:
    """name -> fn() -> list[Detections] (decode: its output), each from `outputs` on the
    device. `device`: name -> jitted fn(outputs) -> padded NMS output."""
    b = outputs["cls_logits"].shape[0]
    ones, sizes = np.ones(b, np.float32), np.tile([canvas], (b, 1))

    def device_path(fn: Callable) -> Callable:
        return lambda: to_detections(jax.device_get(fn(outputs)), ones, sizes)

    paths = {"decode": lambda: jax.device_get(decode(outputs)),
             "device": device_path(device["device"]),
             "host": lambda: to_detections(jax.device_get(decode(outputs)), ones, sizes,
                                           **host_kw)}
    paths.update({name: device_path(fn) for name, fn in device.items() if name != "device"})
    return paths


def kept(dets) -> list[tuple]:
    return [tuple(np.round(d.boxes, 3).ravel()) + tuple(d.labels) for d in dets]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--batch", type=int, nargs="+", default=[1, 8])
    p.add_argument("--canvas", default="320x1024", help="HxW")
    p.add_argument("--topk", type=int, default=1000, help="pre_nms_topk of the decode")
    p.add_argument("--classes", type=int, default=8)
    p.add_argument("--scores", nargs="+", default=["trained", "uniform"],
                   choices=["trained", "uniform"])
    p.add_argument("--runs", type=int, default=30)
    p.add_argument("--score-threshold", type=float, default=0.05)
    p.add_argument("--iou", type=float, default=0.5)
    p.add_argument("--max-detections", type=int, default=100)
    p.add_argument("--no-variants", action="store_true",
                   help="time only device and host (not dev-offset, dev-perclass)")
    p.add_argument("--json", default=None, help="also write the rows here")
    args = p.parse_args()

    h, w = (int(x) for x in args.canvas.lower().split("x"))
    canvas = (h, w)
    anchors = AnchorGenerator()(canvas)
    decode = make_decode_fn(anchors.boxes, anchors.levels, canvas, pre_nms_topk=args.topk)
    nms_kw = dict(score_threshold=args.score_threshold, iou_threshold=args.iou,
                  max_detections=args.max_detections)
    host_kw = dict(score_threshold=args.score_threshold, iou_threshold=args.iou,
                   max_detections=args.max_detections)
    device = {"device": with_device_nms(decode, **nms_kw)}
    if not args.no_variants:
        for name, nms in (("dev-offset", offset_nms_fn(nms_kw)),
                          ("dev-perclass", per_class_nms_fn(nms_kw, args.classes))):
            device[name] = jax.jit(lambda o, nms=nms: nms(decode(o)))
    rng = np.random.default_rng(0)
    d0 = jax.devices()[0]
    print(f"backend {jax.default_backend()} ({d0.device_kind}), jax {jax.__version__}, "
          f"{os.cpu_count()} CPUs, {platform.processor() or platform.machine()}, "
          f"canvas {h}x{w}, {anchors.num} anchors, top-{args.topk}, {args.classes} classes, "
          f"median of {args.runs}")
    rows = []
    for dist in args.scores:
        for b in args.batch:
            out = (trained_like_outputs(anchors.boxes, canvas, b, args.classes, rng)
                   if dist == "trained" else uniform_outputs(anchors.boxes, b, args.classes, rng))
            out = jax.block_until_ready(jax.device_put(out))
            decoded = jax.device_get(decode(out))
            paths = make_paths(out, canvas, decode, device, host_kw)
            results = {name: f() for name, f in paths.items()}
            for f in paths.values():  # second warm-up: compiled, caches hot
                f()
            times: dict[str, list[float]] = {name: [] for name in paths}
            for _ in range(args.runs):
                for name, f in paths.items():
                    t0 = time.perf_counter()
                    f()
                    times[name].append(time.perf_counter() - t0)
            same = kept(results["device"]) == kept(results["host"])
            cand = int((decoded["scores"] > args.score_threshold).sum()) / b
            row = {"scores": dist, "batch": b, "candidates_per_image": cand,
                   "kept_per_image": sum(len(d) for d in results["host"]) / b,
                   "same_kept_boxes": same,
                   **{f"{n}_ms": 1e3 * float(np.median(t)) for n, t in times.items()}}
            rows.append(row)
    names = list(paths)
    print("\nms per batch, decode included (the decode column: decode alone)")
    print("\n| scores | batch | candidates/img | kept/img | "
          + " | ".join(f"{n} ms" for n in names) + " | host / device | same kept |")
    print("|---|---|---|---|" + "---|" * len(names) + "---|---|")
    for r in rows:
        print(f"| {r['scores']} | {r['batch']} | {r['candidates_per_image']:.0f} | "
              f"{r['kept_per_image']:.0f} | "
              + " | ".join(f"{r[n + '_ms']:.2f}" for n in names)
              + f" | {r['host_ms'] / r['device_ms']:.2f}x | {r['same_kept_boxes']} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"backend": jax.default_backend(), "device": d0.device_kind,
                       "args": vars(args), "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
