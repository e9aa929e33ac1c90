"""Images/s of the evaluation path against a per-image host loop like the reference's.

Rows (same model, same random images, already on the device; data loading excluded):

  reference   batch 1 forward, every score/delta/distance to the host, numpy sigmoid and box
              decode of all A anchors, then per class: threshold, cv2 NMS; per image
  batch1      batch 1 forward + device decode (top-k) + host class-wise NMS (our path, B=1)
  batchB      batch B forward + device decode + host NMS: what evaluate.py times as MIT

The model is randomly initialised (full width by default); the heads' zero-initialised
output kernels get N(0, 0.01) weights so that scores and boxes vary. Scores then sit near
the 0.01 prior and nothing would reach NMS; to load NMS like a trained model, one constant is
added to the classification logits (inside the jitted forward, same for every path) so that
about `--candidates` (anchor, class) scores per image pass the score threshold. The table
prints the candidates per image above the threshold and the detections kept.

    .venv/bin/python benchmarks/bench_eval.py --depth 18 --canvas 160 512 --batch 8 --iters 4
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import time

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from distinajax import xla_options
from distinajax.anchors import AnchorGenerator
from distinajax.boxes import BOX_STDS, DWH_CLAMP
from distinajax.config import AnchorConfig, ModelConfig
from distinajax.decode import make_decode_fn
from distinajax.inference.postprocess import to_detections
from distinajax.models import build_model


def reference_postprocess(
    out: dict[str, np.ndarray], anchors: np.ndarray, canvas: tuple[int, int], scale: float,
    image_size: tuple[int, int], *, score_threshold: float, nms_iou: float, max_det: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """One image on the host: out has cls_logits [A, K], box_deltas [A, 4], distance [A].
    -> (boxes, scores, labels, distances, candidates above the threshold)."""
    scores = 1.0 / (1.0 + np.exp(-out["cls_logits"]))  # [A, K]
    d = out["box_deltas"] * np.asarray(BOX_STDS, np.float32)
    aw, ah = anchors[:, 2] - anchors[:, 0], anchors[:, 3] - anchors[:, 1]
    cx, cy = anchors[:, 0] + 0.5 * aw + d[:, 0] * aw, anchors[:, 1] + 0.5 * ah + d[:, 1] * ah
    w = np.exp(np.minimum(d[:, 2], DWH_CLAMP)) * aw
    h = np.exp(np.minimum(d[:, 3], DWH_CLAMP)) * ah
    boxes = np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], 1)
    boxes = np.clip(boxes, 0, [canvas[1], canvas[0], canvas[1], canvas[0]])
    keep_b, keep_s, keep_l, keep_d = [], [], [], []
    candidates = 0
    for c in range(scores.shape[1]):
        idx = np.flatnonzero(scores[:, c] > score_threshold)
        candidates += idx.size
        if not idx.size:
            continue
        b = boxes[idx]
        xywh = np.stack([b[:, 0], b[:, 1], b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]], 1)
        picked = np.asarray(cv2.dnn.NMSBoxes(xywh.tolist(), scores[idx, c].tolist(),
                                             score_threshold, nms_iou), np.int64).reshape(-1)
        keep_b.append(b[picked])
        keep_s.append(scores[idx[picked], c])
        keep_l.append(np.full(picked.size, c))
        keep_d.append(out["distance"][idx[picked]])
    if not keep_s:
        z = np.zeros((0,), np.float32)
        return np.zeros((0, 4), np.float32), z, z.astype(np.int32), z, candidates
    s = np.concatenate(keep_s)
    order = np.argsort(-s, kind="stable")[:max_det]
    hh, ww = image_size
    b = np.clip(np.concatenate(keep_b)[order] / scale, 0, [ww, hh, ww, hh])
    return b, s[order], np.concatenate(keep_l)[order], np.concatenate(keep_d)[order], candidates


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--depth", type=int, default=18)
    p.add_argument("--canvas", type=int, nargs=2, default=[160, 512], metavar=("H", "W"))
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--iters", type=int, default=4, help="timed batches of B images per row")
    p.add_argument("--rounds", type=int, default=3, help="interleaved repeats; best is kept")
    p.add_argument("--width", type=int, default=256, help="FPN and head channels")
    p.add_argument("--head-convs", type=int, default=4)
    p.add_argument("--candidates", type=int, default=500,
                   help="(anchor, class) scores per image above the threshold, about")
    p.add_argument("--score", type=float, default=0.05)
    p.add_argument("--nms-iou", type=float, default=0.5)
    p.add_argument("--max-det", type=int, default=100)
    p.add_argument("--topk", type=int, default=1000, help="pre-NMS top-k of the device decode")
    p.add_argument("--out", default="", help="JSON file for the results")
    args = p.parse_args()

    canvas = (args.canvas[0], args.canvas[1])
    bsz = args.batch
    mcfg = ModelConfig(depth=args.depth, fpn_channels=args.width, head_channels=args.width,
                       head_convs=args.head_convs)
    acfg = AnchorConfig()
    model = build_model(mcfg, acfg.num_anchors)
    anchors = AnchorGenerator.from_config(acfg, mcfg.levels)(canvas)
    variables = jax.jit(lambda r: model.init(r, jnp.zeros((1, *canvas, 3)), train=False))(
        jax.random.key(0))
    # Zero-initialised leaves (the heads' output kernels): small random weights instead.
    leaves, treedef = jax.tree.flatten(variables)
    keys = jax.random.split(jax.random.key(1), len(leaves))
    variables = jax.tree.unflatten(treedef, [
        0.01 * jax.random.normal(k, x.shape, x.dtype) if x.ndim > 1 and not jnp.any(x) else x
        for k, x in zip(keys, leaves, strict=True)
    ])
    raw_forward = jax.jit(lambda v, x: model.apply(v, x, train=False))
    decode = make_decode_fn(anchors.boxes, anchors.levels, canvas, pre_nms_topk=args.topk)
    rng = np.random.default_rng(0)
    n_img = bsz * args.iters
    images = rng.normal(0, 1, (n_img, *canvas, 3)).astype(np.float32)  # normalised noise
    batches = [jnp.asarray(images[i:i + bsz]) for i in range(0, n_img, bsz)]
    singles = [jnp.asarray(images[i:i + 1]) for i in range(n_img)]
    jax.block_until_ready((batches, singles))
    # The logit shift that puts ~`candidates` scores per image above the threshold.
    logits = np.asarray(raw_forward(variables, batches[0])["cls_logits"]).reshape(bsz, -1)
    kth = np.sort(logits, axis=1)[:, -max(args.candidates, 1)]
    shift = float(np.log(args.score / (1 - args.score)) - np.median(kth))

    # Compiled as evaluate.py's forward is (scheduler, kernel library: distinajax.xla_options).
    @functools.partial(jax.jit, compiler_options=xla_options.compiler_options(
        "auto", "auto", "inference"))
    def forward(v, x):
        out = model.apply(v, x, train=False)
        return {**out, "cls_logits": out["cls_logits"] + shift}
    # Original images of KITTI size: boxes map back by /scale as in evaluation.
    scale = canvas[1] / 1242.0
    size = (375, 1242)
    nms_kw = dict(score_threshold=args.score, iou_threshold=args.nms_iou,
                  max_detections=args.max_det)

    compile_s = {}
    t0 = time.perf_counter()
    jax.block_until_ready(decode(forward(variables, batches[0])))
    compile_s["batchB"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(decode(forward(variables, singles[0])))
    compile_s["batch1"] = time.perf_counter() - t0

    def run_reference() -> dict[str, float]:
        cand = kept = 0
        t_fwd = t_post = 0.0
        for x in singles:
            t0 = time.perf_counter()
            out = jax.block_until_ready(forward(variables, x))
            t1 = time.perf_counter()
            out = {k: np.asarray(v[0]) for k, v in jax.device_get(out).items()}
            b, *_, c = reference_postprocess(
                out, anchors.boxes, canvas, scale, size, score_threshold=args.score,
                nms_iou=args.nms_iou, max_det=args.max_det)
            t_fwd, t_post = t_fwd + t1 - t0, t_post + time.perf_counter() - t1
            cand, kept = cand + c, kept + len(b)
        return {"forward": t_fwd, "post": t_post, "candidates": cand, "kept": kept}

    def run_ours(inputs: list[jax.Array]) -> dict[str, float]:
        cand = kept = 0
        t_fwd = t_post = 0.0
        for x in inputs:
            t0 = time.perf_counter()
            out = jax.block_until_ready(forward(variables, x))
            t1 = time.perf_counter()
            dec = jax.device_get(decode(out))
            n = x.shape[0]
            dets = to_detections(dec, np.full(n, scale), np.tile([size], (n, 1)), **nms_kw)
            t_fwd, t_post = t_fwd + t1 - t0, t_post + time.perf_counter() - t1
            cand += int(np.sum(dec["scores"] > args.score))
            kept += sum(len(d) for d in dets)
        return {"forward": t_fwd, "post": t_post, "candidates": cand, "kept": kept}

    rows = {
        "reference": run_reference,
        "batch1": lambda: run_ours(singles),
        f"batch{bsz}": lambda: run_ours(batches),
    }
    run_reference()  # warm-up: first calls of cv2 / numpy paths
    # Rounds interleave the rows so that a change in machine load hits all of them; each
    # row keeps its fastest round.
    best: dict[str, dict[str, float]] = {}
    for _ in range(args.rounds):
        for name, fn in rows.items():
            r = fn()
            if name not in best or r["forward"] + r["post"] < sum(
                    best[name][k] for k in ("forward", "post")):
                best[name] = r

    dev = jax.devices()[0]
    print(f"ResNet-{args.depth} DistinaNet, FPN/head width {args.width}, {args.head_convs} head "
          f"convs, canvas {canvas[0]}x{canvas[1]}, {anchors.num} anchors x "
          f"{mcfg.num_classes} classes; {n_img} images per row, best of {args.rounds} "
          f"rounds; {dev.platform} ({dev.device_kind}), {jax.device_count()} device(s)")
    print(f"compile (forward+decode): batch {bsz} {compile_s['batchB']:.1f} s, batch 1 "
          f"{compile_s['batch1']:.1f} s (not in the timings)\n")
    ref = best["reference"]["forward"] + best["reference"]["post"]
    head = (f"{'path':10s} {'images/s':>9s} {'ms/image':>9s} {'forward':>9s} {'post':>9s} "
            f"{'speed-up':>9s} {'cand/img':>9s} {'kept/img':>9s}")
    print(head)
    print("-" * len(head))
    for name, r in best.items():
        t = r["forward"] + r["post"]
        print(f"{name:10s} {n_img / t:9.2f} {1000 * t / n_img:9.1f} "
              f"{1000 * r['forward'] / n_img:9.1f} {1000 * r['post'] / n_img:9.1f} "
              f"{ref / t:8.2f}x {r['candidates'] / n_img:9.1f} {r['kept'] / n_img:9.1f}")
    print("\nms/image = forward (jitted, to completion) + post (outputs to the host, decode, "
          "NMS, mapping back);\ncand/img: (anchor, class) scores above the threshold (ours: "
          "among the top-k); kept/img: after NMS and max-det")
    if args.out:
        rec = {"depth": args.depth, "canvas": list(canvas), "batch": bsz, "images": n_img,
               "width": args.width, "head_convs": args.head_convs, "compile_s": compile_s,
               "device": f"{dev.platform} ({dev.device_kind})", "load_end": os.getloadavg(),
               "paths": {name: {**r, "images_s": n_img / (r["forward"] + r["post"]),
                                "ms_image": 1000 * (r["forward"] + r["post"]) / n_img}
                         for name, r in best.items()}}
        with open(args.out, "w") as f:
            json.dump(rec, f, indent=1)

if __name__ == "__main__":
    from distinajax.memory import restart_with_hugepages

    restart_with_hugepages()  # as train.py runs: XLA's buffers on transparent huge pages
    main()
