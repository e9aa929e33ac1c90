"""`evaluate.py`'s engine: restore a run, predict a split, score it with the paper's protocol
and the NMS-free path, time inference, and write JSON, a table and plots."""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from distinajax import config as config_lib
from distinajax.anchors import AnchorGenerator
from distinajax.config import Config
from distinajax.data import pipeline
from distinajax.data.datasets import load_splits
from distinajax.data.focal_sources import require_focals
from distinajax.data.splits import overlap_note
from distinajax.evaluation import plots
from distinajax.evaluation.eval_step import make_eval_step
from distinajax.evaluation.evaluator import DetectionEvaluator
from distinajax.evaluation.examples import EXAMPLES, paint_examples
from distinajax.evaluation.nms_free import add_stats, reduce_stats
from distinajax.evaluation.table import format_distance_comparison, format_table
from distinajax.files import atomic_write_text
from distinajax.inference.detections import Detections, GroundTruth
from distinajax.inference.postprocess import to_detections
from distinajax.inference.program import camera_to_metres, make_decode, make_predict_fn
from distinajax.losses import UNIMPORTABLE, make_detection_loss
from distinajax.matching import Matcher
from distinajax.memory import release_freed_memory
from distinajax.models.distinanet import has_distance, has_uncertainty
from distinajax.runs.folder import restore_run
from distinajax.runs.run_folder import RunFolder
from distinajax.runtime import RuntimeOptions

# Mean 3D height per KITTI class (metres), measured on all 40,570 KITTI training objects:
# the pinhole baseline's prior, d = f * H_class / h_box.
KITTI_MEAN_HEIGHTS = {
    "Car": 1.526, "Van": 2.207, "Truck": 3.252, "Pedestrian": 1.761,
    "Person_sitting": 1.275, "Cyclist": 1.737, "Tram": 3.529, "Misc": 1.907,
}
KITTI_FOCAL = 721.5377


def pinhole_distances(det: Detections, class_names: Sequence[str], focal: float) -> np.ndarray:
    """d = f * H_class / h_box for each detection (class mean heights from KITTI)."""
    heights = np.asarray([KITTI_MEAN_HEIGHTS.get(c, 1.6) for c in class_names], np.float32)
    h_box = np.maximum(det.boxes[:, 3] - det.boxes[:, 1], 1.0)
    return (focal * heights[det.labels] / h_box).astype(np.float32)


def make_evaluation_steps(config: Config, model, loss_fn: Callable | None = None,
                          runtime: RuntimeOptions | None = None) -> tuple[Callable, Callable]:
    """-> (jitted eval step returning losses, NMS-free sums and detections, jitted decode).
    With eval.nms resolving to 'device' the decode includes the device NMS (padded, with
    `valid`), else it is the top-k that `to_detections` runs the host NMS on. runtime: the
    compiler's choices (default: the environment's, `RuntimeOptions.from_env`).
    Build once per run and pass to `evaluate_frames(steps=...)` to compile once."""
    runtime = runtime or RuntimeOptions.from_env()
    anchors = AnchorGenerator.from_config(config.anchors, config.model.levels)(
        config.data.canvas)
    decode = make_decode(config)
    loss_cfg = config.loss
    if loss_cfg.distance_loss.startswith(UNIMPORTABLE):
        # a function passed in code that config.json cannot name: the reported loss's
        # distance term is then Huber's (evaluate_run says so); detections are unaffected
        loss_cfg = dataclasses.replace(loss_cfg, distance_loss="huber")
    loss_fn = loss_fn or make_detection_loss(
        loss_cfg, uncertainty=config.model.distance_uncertainty)
    step = make_eval_step(model, loss_fn, anchors.boxes,
                          Matcher.from_config(config.anchors), decode_fn=decode,
                          to_metres=camera_to_metres(config),
                          xla_scheduler=runtime.xla_scheduler,
                          xla_ynnpack=runtime.xla_ynnpack)
    return step, decode


def evaluate_frames(
    config: Config,
    model,
    variables: dict,
    frames,
    *,
    timing: bool = True,
    pinhole: bool = True,
    timing_batches: int = 10,
    loss_fn: Callable | None = None,
    steps: tuple[Callable, Callable] | None = None,
    log: Callable[[str], None] = print,
    runtime: RuntimeOptions | None = None,
    examples: int = 0,
) -> dict[str, Any]:
    """The paper protocol, the NMS-free metrics, the losses and (optionally) inference
    timing over `frames`; one forward pass per batch feeds all metrics. runtime: how the
    steps compile when `steps` is not given (`make_evaluation_steps`), and the timing.
    examples: the first that many frames' (image path, detections, ground truth) come back
    under "examples" (not JSON: `evaluate_run` paints them)."""
    from distinajax.parallel import make_mesh, shard_batch

    ec, dc = config.eval, config.data
    if ec.max_frames:
        frames = frames[: ec.max_frames]
    mesh = make_mesh()
    step, decode = steps or make_evaluation_steps(config, model, loss_fn, runtime)
    names = list(dc.classes)
    kw = dict(num_classes=len(names), class_names=names, iou_threshold=ec.match_iou,
              distance_bin=ec.distance_bin, levels=tuple(config.model.levels))
    # sigma calibration for the model's own detections (the pinhole baseline has no sigma)
    uncertainty = config.model.distance_uncertainty if has_uncertainty(config.model) else "none"
    evaluator = DetectionEvaluator(**kw, distance_uncertainty=uncertainty)
    # the pinhole comparison is the paper protocol only: no difficulty levels for it
    baseline = DetectionEvaluator(**kw, difficulties=()) if pinhole else None
    sums = stats = None
    timed_batches: list[dict] = []
    kept: list[tuple[str, Detections, GroundTruth]] = []
    ds = pipeline.build_eval_dataset(frames, dc, batch_size=ec.batch_size)
    for batch in pipeline.make_iterator(ds, workers=0):
        dev = shard_batch(batch, mesh)
        s, st, decoded = step(variables, dev)
        if sums is None:  # the first batch compiled the step: its freed heap back to the OS
            jax.block_until_ready(s)
            release_freed_memory()
        sums, stats = add_stats(sums, s), add_stats(stats, st)
        if timing and len(timed_batches) <= timing_batches and np.all(batch["valid"]):
            timed_batches.append(dev)
        dets = to_detections(jax.device_get(decoded), batch["scale"], batch["image_size"],
                             score_threshold=ec.score_threshold, iou_threshold=ec.nms_iou,
                             max_detections=ec.max_detections)
        for det, idx, ok in zip(dets, batch["index"], batch["valid"], strict=True):
            if not ok:
                continue
            frame = frames[int(idx)]
            gt = GroundTruth.from_annotation(frame)
            evaluator.add(det, gt)
            if len(kept) < examples:
                kept.append((frame.image_path, det, gt))
            # KITTI frames whose calib was unreadable (counted by the reader) have no focal
            # length: only their pinhole comparison is dropped. Other formats carry no calib
            # and use KITTI's focal length.
            if baseline is not None and not (frame.calib_p2 is None and dc.dataset == "kitti"):
                p2 = frame.calib_p2
                focal = float(p2[0, 0]) if p2 is not None else KITTI_FOCAL
                baseline.add(Detections(det.boxes, det.scores, det.labels,
                                        pinhole_distances(det, names, focal), det.levels), gt)
    results = evaluator.compute(include_curves=True)
    # A RetinaNet has no distance output: its distances decode to NaN, so every distance
    # metric above is None; say why instead of leaving a reader to guess.
    results["distance_applicable"] = has_distance(config.model)
    results["distance_note"] = None if results["distance_applicable"] else (
        f"n/a: model.variant={config.model.variant} has no distance head")
    sums = {k: float(v) for k, v in jax.device_get(sums).items()} if sums else {}
    n = max(sums.get("images", 0.0), 1.0)
    results["losses"] = {
        "cls": sums.get("cls", 0.0) / n,
        "box": sums.get("box", 0.0) / n,
        "distance": sums.get("distance", 0.0) / max(sums.get("images_with_objects", 0.0), 1.0),
    }
    results["losses"]["loss"] = (results["losses"]["cls"] + results["losses"]["box"]
                                 + config.loss.distance_weight * results["losses"]["distance"])
    results["nms_free"] = reduce_stats(jax.device_get(stats)) if stats is not None else None
    if baseline is not None:
        b = baseline.compute(include_curves=False)
        results["pinhole_baseline"] = {"distance": b["distance"],
                                       "note": "f * H_class / h_box on the same detections"}
    results["timing"] = _time_inference(model, variables, decode, timed_batches, config,
                                        runtime) if timing else None
    if examples:
        results["examples"] = kept
    return results


def _time_inference(model, variables: dict, decode, batches: list[dict],
                    config: Config, runtime: RuntimeOptions | None = None) -> dict | None:
    """Mean seconds per image of forward + device decode + NMS (where eval.nms puts it), after
    a warm-up batch; the batches are already on the device, so data loading is excluded."""
    if not batches:
        return None
    if len(batches) == 1:  # a split of one full batch: time that batch again once compiled
        batches = batches * 2
    ec = config.eval
    runtime = runtime or RuntimeOptions.from_env()
    predict = make_predict_fn(model, runtime.xla_scheduler,  # as predict.py compiles it
                              runtime.xla_ynnpack)
    times = []
    for i, dev in enumerate(batches):
        t0 = time.perf_counter()
        decoded = jax.device_get(decode(predict(variables, dev["image"])))
        n = decoded["scores"].shape[0]
        to_detections(decoded, np.ones(n, np.float32), np.tile(config.data.canvas, (n, 1)),
                      score_threshold=ec.score_threshold, iou_threshold=ec.nms_iou,
                      max_detections=ec.max_detections)
        if i > 0:  # the first call compiles
            times.append((time.perf_counter() - t0) / n)
    d = jax.devices()[0]
    return {
        "mean_seconds_per_image": float(np.mean(times)),
        "median_seconds_per_image": float(np.median(times)),
        "batch_size": ec.batch_size,
        "device": str(d.device_kind),
        "platform": d.platform,
        "timed_batches": len(times),
        "nms": "device" if "valid" in decoded else "host",
        "what": "jitted forward + device decode + NMS, after warm-up",
    }


def _results_folder(out: Path, run: dict[str, Any], log: Callable[[str], None]) -> Path:
    """`out`, unless it holds the results of another evaluation (another checkpoint step,
    split or data; the sweep and train.py read RUN/eval_test/results.json as the run's test
    result): then the first free `out_1`, `out_2`, ... Re-evaluating the same thing
    refreshes its folder."""
    same = ("step", "split", "data")
    candidate, n = out, 0
    while (candidate / "results.json").exists():
        try:
            prior = json.loads((candidate / "results.json").read_text()).get("run", {})
        except (OSError, ValueError):
            prior = {}
        if all(prior.get(k, run[k]) == run[k] for k in same):  # files of before: no "data"
            break
        n += 1
        candidate = out.with_name(f"{out.name}_{n}")
    if candidate != out:
        log(f"note: {out / 'results.json'} holds another evaluation (checkpoint step, split "
            f"or data); writing {candidate / 'results.json'}")
    return candidate


def evaluate_run(
    workdir: str | Path,
    *,
    checkpoint: str | int = "best",
    split: str = "test",
    data_root: str | None = None,
    overrides: Sequence[str] = (),
    out_dir: str | Path | None = None,
    log: Callable[[str], None] = print,
    runtime: RuntimeOptions | None = None,
    examples: int = 4,
) -> dict[str, Any]:
    """Evaluates a run on a split; writes results.json and plots into out_dir. runtime:
    how its programs compile (default: the environment's, `RuntimeOptions.from_env`)."""
    workdir = Path(workdir)
    config = trained = config_lib.load(RunFolder(workdir).config)
    config_lib.check_eval_overrides(overrides)
    if data_root:  # as train.py's --data: read that folder (a generated set as KITTI)
        config = config_lib.with_data_root(config, data_root)
    config = config_lib.apply_overrides(config, overrides)
    config, model, variables, step = restore_run(workdir, checkpoint, config)
    # Evaluation may regenerate a run's missing scenes (the same seed gives the same set) but
    # never replaces a complete set made with other settings: other runs may be using it.
    where = ("dataset", "root", "split_dir", "csv_classes", "cache_dir")
    own = all(getattr(config.data, k) == getattr(trained.data, k) for k in where)
    # The run's own data: the split it trained with (its folder's copy first). Other data:
    # that data's split files, or a split made in memory; nothing written into the run.
    splits, info = load_splits(config.data, seed=config.train.seed, splits=(split,),
                            split_out=workdir if own else None, on_error="collect", log=log,
                            replace_generated=False, run_split_first=own,
                            write_split_files=own)
    frames = require_focals(splits[split], config, log)
    if config.loss.distance_loss.startswith(UNIMPORTABLE):
        log(f"loss.distance_loss={config.loss.distance_loss!r} cannot be rebuilt from "
            "config.json: the reported loss uses Huber's distance term (the metrics do not "
            "depend on it)")
    results = evaluate_frames(config, model, variables, frames, log=log,
                              runtime=runtime or RuntimeOptions.from_env(), examples=examples)
    kept = results.pop("examples", [])
    note = overlap_note(info)
    if note:  # the train split shares frames with this one, on purpose: every result says so
        results["split_overlap"] = {"note": note, **info["split_overlap"]}
        log(note)
    results["run"] = {"workdir": str(workdir), "checkpoint": str(checkpoint), "step": step,
                      "split": split, "frames": len(frames), "config": config.name,
                      "data": {"dataset": config.data.dataset,
                               "root": config.data.root or config.data.cache_dir,
                               "split_dir": config.data.split_dir}}
    out = _results_folder(Path(out_dir) if out_dir else RunFolder(workdir).eval_dir(split),
                          results["run"], log)
    out.mkdir(parents=True, exist_ok=True)
    curves = results.pop("pr_curves", None)
    atomic_write_text(out / "results.json", json.dumps(results, indent=2) + "\n")
    results["pr_curves"] = curves
    plots.plot_pr_curves(results, out / "pr_curves.png")
    plots.plot_mae_by_distance(results, out / "mae_by_distance.png")
    plots.plot_mae_by_level(results, out / "mae_by_level.png")
    if results.get("calibration"):
        plots.plot_reliability(results, out / "reliability.png")
    painted = paint_examples(kept, config.data.classes, out / EXAMPLES)
    t = results.get("timing") or {}
    log(f"\n{config.name} @ step {step}, split {split} ({len(frames)} frames)")
    log(format_table(results, mit_seconds=t.get("mean_seconds_per_image")))
    log(format_distance_comparison(results))
    log(f"wrote {out / 'results.json'} and plots in {out}"
        + (f"; {len(painted)} painted test frames in {out / EXAMPLES}" if painted else ""))
    results["run"]["out_dir"] = str(out)
    results["run"]["examples"] = [str(p) for p in painted]
    return results
