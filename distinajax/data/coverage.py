"""Anchor coverage of a dataset: which objects some anchor can be trained on.

    python -m distinajax.data anchors [ROOT] --config NAME [--set SECTION.KEY=VALUE ...]
                                      [--grid 2.0:5.0:0.25] [--csv-classes CLASSES.csv]

An object is *covered* when at least one anchor reaches IoU >= `anchors.fg_iou` with its
box on the network's canvas: only then does the matcher give it a positive anchor (with
`anchors.allow_low_quality` off, as in the reference), so an uncovered object is never
learned and can only be found by a neighbouring anchor's regression. Boxes are placed on
the canvas by the pipeline's evaluation transform (`transforms.resize_scale`, the same
multiply by `scale`, clip to the canvas; no flip or scale jitter), and anchors come from
`AnchorGenerator` for the config's levels, ratios and scales.

The report gives the covered share overall, by class, by box height on the canvas and by
distance, at the config's `anchors.size_factor` and at the grid's best one, and the command
that trains with the best one. Every function but `command` is pure (numpy in, numpy out);
the IoU is `distinajax.boxes.pairwise_iou`, jitted over chunks of objects.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import math
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from distinajax.anchors import AnchorGenerator
from distinajax.data import transforms as T
from distinajax.data.records import FrameAnnotation

# Box height on the canvas, px: P3's smallest anchor is 8 * size_factor px high at ratio 1.
HEIGHT_BINS: tuple[float, ...] = (0, 8, 12, 16, 24, 32, 48, 64, 128, math.inf)
DISTANCE_BINS: tuple[float, ...] = (0, 10, 20, 30, 40, 50, 60, math.inf)  # metres
DEFAULT_GRID = "1.0:5.0:0.25"
NEAR_COVERAGE = 0.005  # coverage within half a point of the best counts as a tie in notes
# Upper bound on objects x anchors per jitted IoU call (float32 values: 32 MiB each).
_PAIRS_PER_CALL = 1 << 23


@dataclasses.dataclass(frozen=True)
class CanvasObjects:
    """Every object of a frame list, placed on the canvas.

    boxes [N, 4] float32 x1 y1 x2 y2 canvas px; labels [N] int32; distances [N] float32 m.
    """

    boxes: np.ndarray
    labels: np.ndarray
    distances: np.ndarray

    @property
    def num(self) -> int:
        return int(self.boxes.shape[0])

    @property
    def heights(self) -> np.ndarray:
        """[N] box heights on the canvas, px."""
        return self.boxes[:, 3] - self.boxes[:, 1]


@dataclasses.dataclass(frozen=True)
class Group:
    """Objects of one class or bin: how many there are and how many are covered."""

    name: str
    total: int
    covered: int

    @property
    def share(self) -> float | None:
        return self.covered / self.total if self.total else None


@dataclasses.dataclass(frozen=True)
class CoverageReport:
    size_factor: float
    fg_iou: float
    overall: Group
    by_class: tuple[Group, ...]
    by_height: tuple[Group, ...]
    by_distance: tuple[Group, ...]


def canvas_objects(frames: Sequence[FrameAnnotation], min_side: int, max_side: int,
                   canvas: tuple[int, int]) -> CanvasObjects:
    """The objects of `frames` as the evaluation pipeline puts them on the canvas (H, W).

    Uses each frame's recorded image size (no image is decoded): scale = resize_scale(...),
    boxes * scale, clipped to the canvas, exactly as `pipeline._targets` without a flip.
    """
    boxes, labels, distances = [], [], []
    for frame in frames:
        h, w = (int(s) for s in frame.image_size)
        scale = T.resize_scale(h, w, min_side, max_side, canvas)
        b = np.asarray(frame.boxes, np.float32).reshape(-1, 4) * np.float32(scale)
        boxes.append(T.clip_boxes(b, canvas[0], canvas[1]))
        labels.append(np.asarray(frame.labels, np.int32).reshape(-1))
        distances.append(np.asarray(frame.distances, np.float32).reshape(-1))
    if not boxes:
        return CanvasObjects(np.zeros((0, 4), np.float32), np.zeros(0, np.int32),
                             np.zeros(0, np.float32))
    return CanvasObjects(np.concatenate(boxes), np.concatenate(labels),
                         np.concatenate(distances))


@functools.cache
def _iou_stats_fn() -> Callable:
    import jax
    import jax.numpy as jnp

    from distinajax.boxes import pairwise_iou

    def stats(boxes, anchors, fg_iou):
        iou = pairwise_iou(boxes, anchors)  # [n, A]
        return iou.max(axis=1), jnp.sum(iou >= fg_iou, axis=1, dtype=jnp.int32)

    return jax.jit(stats)


def anchor_iou_stats(boxes: np.ndarray, anchors: np.ndarray, fg_iou: float = 0.5,
                     ) -> tuple[np.ndarray, np.ndarray]:
    """[N, 4] object boxes, [A, 4] anchors -> (best [N] float32: each object's highest
    anchor IoU, positives [N] int32: how many anchors reach IoU >= fg_iou with it).

    Chunked over objects so that one call holds at most ~8M pairs; chunks are padded to
    one size so the function compiles once per anchor set.
    """
    n = boxes.shape[0]
    if n == 0 or anchors.shape[0] == 0:
        return np.zeros(n, np.float32), np.zeros(n, np.int32)
    chunk = max(1, min(n, _PAIRS_PER_CALL // anchors.shape[0]))
    fn = _iou_stats_fn()
    best, count = np.empty(n, np.float32), np.empty(n, np.int32)
    padded = np.zeros((chunk, 4), np.float32)  # zero boxes: IoU 0, results discarded
    for start in range(0, n, chunk):
        part = boxes[start:start + chunk]
        padded[:] = 0.0
        padded[: part.shape[0]] = part
        b, c = fn(padded, anchors, np.float32(fg_iou))
        best[start:start + part.shape[0]] = np.asarray(b)[: part.shape[0]]
        count[start:start + part.shape[0]] = np.asarray(c)[: part.shape[0]]
    return best, count


def best_anchor_iou(boxes: np.ndarray, anchors: np.ndarray) -> np.ndarray:
    """[N, 4] object boxes, [A, 4] anchors -> [N] float32: each object's highest anchor IoU."""
    return anchor_iou_stats(boxes, anchors)[0]


def anchor_boxes(levels: Sequence[int], ratios: Sequence[float], scales: Sequence[float],
                 size_factor: float, canvas: tuple[int, int]) -> np.ndarray:
    """[A, 4] float32: the anchors the model uses on this canvas (AnchorGenerator)."""
    return AnchorGenerator(levels, ratios, scales, size_factor)(canvas).boxes


def _bin_names(edges: Sequence[float], unit: str) -> list[str]:
    names = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        names.append(f">= {lo:g} {unit}" if math.isinf(hi) else f"{lo:g}-{hi:g} {unit}")
    return names


def _groups(keys: np.ndarray, covered: np.ndarray, names: Sequence[str]) -> tuple[Group, ...]:
    """keys [N] int in [0, len(names)) (others are not counted), covered [N] bool."""
    ok = (keys >= 0) & (keys < len(names))
    total = np.bincount(keys[ok], minlength=len(names))
    hit = np.bincount(keys[ok & covered], minlength=len(names))
    return tuple(Group(n, int(t), int(c)) for n, t, c in zip(names, total, hit, strict=True))


def coverage_report(objects: CanvasObjects, best_iou: np.ndarray, fg_iou: float,
                    class_names: Sequence[str], size_factor: float,
                    height_bins: Sequence[float] = HEIGHT_BINS,
                    distance_bins: Sequence[float] = DISTANCE_BINS) -> CoverageReport:
    """Covered = best_iou >= fg_iou, counted overall, by class, height and distance bin.

    best_iou [N] from `best_anchor_iou`. Bins are [lo, hi) with the given edges.
    """
    covered = best_iou >= fg_iou
    # digitize gives 1..len(edges)-1 inside the edges: shift to bin indices.
    h_key = np.digitize(objects.heights, height_bins) - 1
    d_key = np.digitize(objects.distances, distance_bins) - 1
    return CoverageReport(
        size_factor=float(size_factor),
        fg_iou=float(fg_iou),
        overall=Group("all", objects.num, int(covered.sum())),
        by_class=_groups(objects.labels, covered, list(class_names)),
        by_height=_groups(h_key, covered, _bin_names(height_bins, "px")),
        by_distance=_groups(d_key, covered, _bin_names(distance_bins, "m")),
    )


@dataclasses.dataclass(frozen=True)
class SearchPoint:
    """One size factor of the grid: covered share, and positive anchors per covered object."""

    size_factor: float
    coverage: float
    positives: float


def search_size_factor(objects: CanvasObjects, levels: Sequence[int], ratios: Sequence[float],
                       scales: Sequence[float], canvas: tuple[int, int], fg_iou: float,
                       grid: Sequence[float]) -> list[SearchPoint]:
    """One SearchPoint per factor of `grid`, in grid order."""
    out = []
    for factor in grid:
        anchors = anchor_boxes(levels, ratios, scales, factor, canvas)
        best, count = anchor_iou_stats(objects.boxes, anchors, fg_iou)
        covered = best >= fg_iou
        out.append(SearchPoint(float(factor), float(covered.mean()) if objects.num else 0.0,
                               float(count[covered].mean()) if covered.any() else 0.0))
    return out


def best_factor(search: Sequence[SearchPoint], current: float) -> float:
    """The factor of highest coverage; among equal ones, the nearest to `current`."""
    if not search:
        raise ValueError("best_factor: the size-factor grid is empty")
    return max(search, key=lambda p: (p.coverage, -abs(p.size_factor - current))).size_factor


def parse_grid(text: str) -> tuple[float, ...]:
    """"2.0:5.0:0.25" (start:stop:step, stop included) or "2.5,3,3.5" -> factors."""
    try:
        if ":" in text:
            start, stop, step = (float(t) for t in text.split(":"))
            if step <= 0 or stop < start:
                raise ValueError("need step > 0 and stop >= start")
            count = int(math.floor((stop - start) / step + 1e-9)) + 1
            values = tuple(round(start + i * step, 6) for i in range(count))
        else:
            values = tuple(float(t) for t in text.split(",") if t.strip())
    except ValueError as e:
        raise argparse.ArgumentTypeError(
            f"--grid {text!r}: {e} (use start:stop:step, e.g. {DEFAULT_GRID}, or a,b,c)"
        ) from None
    if not values or min(values) <= 0:
        raise argparse.ArgumentTypeError(f"--grid {text!r}: give positive size factors")
    return values


def format_report(current: CoverageReport, best: CoverageReport,
                  search: Sequence[SearchPoint], command: str) -> str:
    """The text the `anchors` command prints: both reports side by side, grid, command."""
    def row(a: Group, b: Group) -> str:
        def pct(g: Group) -> str:
            return "    -" if g.share is None else f"{100 * g.share:5.1f}%"
        return f"  {a.name:<16} {a.total:>7}  {pct(a):>7}  {pct(b):>7}"

    head = (f"  {'':<16} {'objects':>7}  {'sf ' + format(current.size_factor, 'g'):>7}  "
            f"{'sf ' + format(best.size_factor, 'g'):>7}")
    lines = [f"anchor coverage: objects with an anchor at IoU >= {current.fg_iou:g} "
             f"(sf = anchors.size_factor)", "", head, row(current.overall, best.overall)]
    for title, a_groups, b_groups in (
            ("by class", current.by_class, best.by_class),
            ("by box height on the canvas", current.by_height, best.by_height),
            ("by distance", current.by_distance, best.by_distance)):
        lines += ["", title]
        lines += [row(a, b) for a, b in zip(a_groups, b_groups, strict=True) if a.total]
    lines += ["", "size factor  coverage  positive anchors per covered object"]
    for p in search:
        mark = ("  <- current" if p.size_factor == current.size_factor
                else "  <- best" if p.size_factor == best.size_factor else "")
        lines.append(f"  {p.size_factor:>9g}  {100 * p.coverage:7.1f}%  {p.positives:6.1f}"
                     + mark)
    if best.size_factor == current.size_factor:
        lines += ["", f"anchors.size_factor={current.size_factor:g} is already the best of "
                  "the grid."]
    else:
        lines += ["", f"best anchors.size_factor={best.size_factor:g}: coverage "
                  f"{100 * current.overall.share:.1f}% -> {100 * best.overall.share:.1f}%. "
                  "Train with it:", f"  {command}"]
    # Larger anchors give each covered object more positive anchors (more training signal):
    # point out a larger factor that covers practically as many objects.
    best_cov = max(p.coverage for p in search)
    near = [p for p in search if p.size_factor > best.size_factor
            and p.coverage >= best_cov - NEAR_COVERAGE]
    if near:
        alt = max(near, key=lambda p: p.size_factor)
        at_best = next(p for p in search if p.size_factor == best.size_factor)
        lines += [f"note: anchors.size_factor={alt.size_factor:g} covers "
                  f"{100 * alt.coverage:.1f}% (within {100 * NEAR_COVERAGE:g} points) with "
                  f"{alt.positives:.1f} positive anchors per covered object instead of "
                  f"{at_best.positives:.1f}."]
    factors = [p.size_factor for p in search]
    if len(factors) > 1 and best.size_factor in (min(factors), max(factors)):
        lines += [f"note: {best.size_factor:g} is at the edge of the grid "
                  f"({min(factors):g}..{max(factors):g}): a wider --grid may find more."]
    return "\n".join(lines)


# ------------------------------------------------------------------------------ the command


def _load(cfg, root: str | None, csv_classes: str | None,
          log: Callable[[str], None]) -> tuple[list[FrameAnnotation], tuple[str, ...], str]:
    """-> (frames, class names, where they came from) for the config's data or ROOT."""
    from distinajax.config import ConfigError
    from distinajax.data.kitti import read_kitti

    data = cfg.data
    if (root is not None and root.endswith(".csv")) or (root is None and data.dataset == "csv"):
        from distinajax.data.csv_format import read_csv_dataset

        ann = root or data.root
        classes_file = csv_classes or data.csv_classes
        if not ann or not classes_file:
            raise ConfigError("a CSV dataset needs the annotations file and --csv-classes "
                              "CLASSES.csv (or data.root / data.csv_classes)")
        frames, summary = read_csv_dataset(ann, classes_file, on_error="collect")
        source = str(ann)
    else:
        if root is None and data.dataset == "synthetic":
            from distinajax.data.datasets import ensure_synthetic

            root = str(ensure_synthetic(data, cfg.train.seed, log))
        root = root or data.root
        if not root:
            raise ConfigError("no dataset: give ROOT, or --set data.root=/path/to/kitti/training")
        if not (Path(root) / "label_2").is_dir():
            raise ConfigError(f"{root}: no label_2/ folder (expected the KITTI training "
                              "layout, or a .csv annotations file)")
        frames, summary = read_kitti(root, classes=data.classes, class_map=data.class_map,
                                     distance_target=data.distance_target, on_error="collect")
        source = str(root)
    if not summary.ok:
        log(f"note: {source}: {summary.rejected_frames} frames and "
            f"{sum(summary.rejected.values())} objects rejected and left out; "
            f"`python -m distinajax.data check {source}` lists them")
    return frames, tuple(summary.classes), source


def command(args: argparse.Namespace, log: Callable[[str], None] = print) -> int:
    """Runs `anchors`: loads the data, reports coverage now and at the grid's best factor."""
    from distinajax import config as config_lib
    from distinajax.data.pipeline import PipelineParams, overflow_stats

    cfg = config_lib.apply_overrides(config_lib.load_preset(args.config), args.set)
    frames, class_names, source = _load(cfg, args.root, args.csv_classes, log)
    d, a = cfg.data, cfg.anchors
    objects = canvas_objects(frames, d.min_side, d.max_side, tuple(d.canvas))
    if objects.num == 0:
        log(f"{source}: no objects to cover")
        return 1
    levels = tuple(cfg.model.levels)
    grid = sorted(set(args.grid) | {float(a.size_factor)})
    search = search_size_factor(objects, levels, a.ratios, a.scales, tuple(d.canvas),
                                a.fg_iou, grid)
    best = best_factor(search, a.size_factor)
    reports = []
    for factor in (a.size_factor, best):
        anchors = anchor_boxes(levels, a.ratios, a.scales, factor, tuple(d.canvas))
        reports.append(coverage_report(objects, best_anchor_iou(objects.boxes, anchors),
                                       a.fg_iou, class_names, factor))
    data_arg = f" --data {args.root}" if args.root else ""
    if args.root and args.root.endswith(".csv"):
        data_arg += " --set data.dataset=csv" + (
            f" --set data.csv_classes={args.csv_classes}" if args.csv_classes else "")
    sets = "".join(f" --set {s}" for s in args.set if not s.startswith("anchors.size_factor="))
    cmd = (f"python train.py --config {args.config}{data_arg}{sets} "
           f"--set anchors.size_factor={best:g}")
    over = overflow_stats(frames, PipelineParams.from_config(d))
    log(f"{source}: {len(frames)} frames, {objects.num} objects, canvas "
        f"{d.canvas[0]}x{d.canvas[1]} (min_side {d.min_side}, max_side {d.max_side}), "
        f"levels {levels}, config {args.config}")
    if over.boxes_dropped:
        log(f"note: {over.boxes_dropped} objects in {over.frames_over} frames are beyond "
            f"data.max_boxes={d.max_boxes}: counted here, never trained as positives")
    log(format_report(reports[0], reports[1], search, cmd))
    return 0
