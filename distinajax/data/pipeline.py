"""Deterministic grain input pipeline with one fixed canvas shape per run.

Training: range(len(frames)) -> seed -> shuffle -> repeat (forever, reshuffled each epoch)
-> random_map(load + augment) -> batch (drop remainder) -> every N-th batch (N processes)
-> IterDataset.
Evaluation: range(padded length) -> map(load, or a padding element) -> batch -> IterDataset.

The source is the frame *index*, not the FrameAnnotation, so every element carries the
position of its frame in the list (`index`) for looking up ids and paths afterwards.

Per frame (`load_example`): cv2.imread (BGR uint8) -> resize (bilinear, uint8) -> RGB ->
optional flip / photometric jitter -> ImageNet normalisation written into a zero canvas
(bottom/right padding = 0 after normalisation = the mean colour) -> targets padded to
`max_boxes` / `max_ignore` with validity masks.

Scale: scale = min(min_side / short, max_side / long) * jitter, reduced further when the
resized image would not fit the canvas (the image is never cropped). The resized size is
round(size * scale) and boxes are multiplied by exactly `scale`, so
`original px = canvas px / scale` undoes it (boxes of flipped training images are mirrored
about the resized width).

Element (numpy dict; a batch adds a leading B axis):
    image          [H, W, 3] float32  normalised, zero padding
    boxes          [max_boxes, 4] float32  x1 y1 x2 y2 canvas px (0 padding)
    labels         [max_boxes] int32  (-1 padding)
    distances      [max_boxes] float32  metres (0 padding)
    box_valid      [max_boxes] bool
    ignore_boxes   [I, 4] float32  canvas px (0 padding); I = max_ignore, or more for a
                               dataset whose frames need more (`fit_ignore_slots`)
    ignore_valid   [I] bool
    scale          [] float32  canvas px = original px * scale
    focal          [] float32  focal length in canvas px (data.focal_sources.frame_focal x
                               scale, so scale augmentation included); 0: none / padding
    image_size     [2] int32  original (h, w)
    index          [] int32  position of the frame in `frames` (-1: none / padding)
    valid          [] bool  False for padding elements of the last eval batch

Overflow: a frame with more than `max_boxes` objects keeps its `max_boxes` largest boxes
(by area: the small ones are the far, least reliable ones) as targets; the rest become
ignore regions, so their anchors are ignored, never trained as background. A dataset sizes
its ignore slots from its frames (`fit_ignore_slots`): `max_ignore`, or the most ignore
regions (DontCare regions plus objects beyond `max_boxes`) one of its frames has, if more.
So every ignore region has a slot, and the shapes are fixed for the frame list (a run's
training frames; an evaluation's frames). `load_example` alone fills the `max_ignore`
slots it is given with the largest regions (a larger region covers more anchors).
Nothing is hidden: `overflow_stats(frames, cfg)` counts the objects beyond `max_boxes` and
the slots used up front without decoding any image, the training loop logs its `message`,
and `strict=True` raises instead.
Boxes that become degenerate after resizing or flipping are kept, clipped to the canvas.

Determinism: all per-element randomness comes from grain's `random_map`, which hands the
transform a Philox generator keyed by (derived seed, global element index), so batches
(augmentations included) depend only on the seed, never on the worker count or timing.
Iterators support get_state()/set_state() to resume at the exact next batch.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import TYPE_CHECKING

import cv2
import grain
import numpy as np

from distinajax.data import transforms as T
from distinajax.data.focal_sources import frame_focal
from distinajax.data.records import DataFormatError, FrameAnnotation

if TYPE_CHECKING:  # config is only read through attributes; keeps workers' imports light
    from distinajax.config import DataConfig

Example = dict[str, np.ndarray]

# Thread prefetch inside each process (main or worker). grain's defaults (16 threads,
# 500 elements) are meant for tiny records; ours are ~4 MB per image.
DEFAULT_READ_THREADS = 2
DEFAULT_READ_BUFFER = 4


@dataclasses.dataclass(frozen=True)
class PipelineParams:
    """The slice of DataConfig the per-frame transform needs (small and cheap to pickle)."""

    min_side: int = 608
    max_side: int = 1024
    canvas: tuple[int, int] = (320, 1024)
    max_boxes: int = 32
    max_ignore: int = 16
    hflip_prob: float = 0.5
    photometric: bool = False
    scale_jitter: tuple[float, float] = (1.0, 1.0)
    strict: bool = False

    @classmethod
    def from_config(
        cls, data_cfg: DataConfig | PipelineParams, strict: bool = False
    ) -> PipelineParams:
        if isinstance(data_cfg, PipelineParams):
            return dataclasses.replace(data_cfg, strict=strict or data_cfg.strict)
        lo, hi = data_cfg.scale_jitter
        if not 0.0 < lo <= hi:
            raise ValueError(f"data.scale_jitter={data_cfg.scale_jitter!r}: need 0 < lo <= hi")
        if not 0.0 <= data_cfg.hflip_prob <= 1.0:
            raise ValueError(f"data.hflip_prob={data_cfg.hflip_prob} must be in [0, 1]")
        return cls(
            min_side=int(data_cfg.min_side),
            max_side=int(data_cfg.max_side),
            canvas=(int(data_cfg.canvas[0]), int(data_cfg.canvas[1])),
            max_boxes=int(data_cfg.max_boxes),
            max_ignore=int(data_cfg.max_ignore),
            hflip_prob=float(data_cfg.hflip_prob),
            photometric=bool(data_cfg.photometric),
            scale_jitter=(float(lo), float(hi)),
            strict=strict,
        )


@dataclasses.dataclass(frozen=True)
class Augmentation:
    """The random choices for one element; the default is the identity."""

    hflip: bool = False
    scale_jitter: float = 1.0
    photometric: T.PhotometricFactors | None = None

    @classmethod
    def draw(cls, rng: np.random.Generator, params: PipelineParams) -> Augmentation:
        # Always draw every value in the same order so one option does not shift another.
        hflip = bool(rng.random() < params.hflip_prob)
        lo, hi = params.scale_jitter
        jitter = float(rng.uniform(lo, hi))  # exactly lo when lo == hi
        factors = T.PhotometricFactors.draw(rng)
        return cls(
            hflip=hflip,
            scale_jitter=jitter,
            photometric=factors if params.photometric else None,
        )


# ------------------------------------------------------------------------------ per frame


def preprocess_image(
    image_rgb: np.ndarray, data_cfg: DataConfig | PipelineParams
) -> tuple[np.ndarray, float]:
    """Resizes and normalises one RGB image for the network, exactly as evaluation does.

    image_rgb: [h, w, 3] uint8 RGB (any size). Returns (image [H, W, 3] float32 on the
    configured canvas, scale) with canvas px = original px * scale.
    """
    params = PipelineParams.from_config(data_cfg)
    if image_rgb.ndim != 3 or image_rgb.shape[2] != 3:
        raise ValueError(f"expected an [h, w, 3] RGB image, got shape {image_rgb.shape}")
    h, w = image_rgb.shape[:2]
    scale = T.resize_scale(h, w, params.min_side, params.max_side, params.canvas)
    resized = T.resize_image(image_rgb, T.resized_size(h, w, scale, params.canvas))
    return T.normalize_into(resized, params.canvas), scale


def _targets(
    frame: FrameAnnotation, params: PipelineParams, scale: float, flip_width: int | None
) -> Example:
    """Box targets in canvas px, padded to fixed sizes. flip_width: resized width if flipped."""
    canvas_h, canvas_w = params.canvas

    def place(boxes: np.ndarray) -> np.ndarray:
        out = np.asarray(boxes, np.float32).reshape(-1, 4) * np.float32(scale)
        if flip_width is not None:
            out = T.hflip_boxes(out, float(flip_width))
        return T.clip_boxes(out, canvas_h, canvas_w)

    sel = select_targets(frame, params)
    if params.strict and (sel.boxes_dropped or sel.ignore_dropped):
        raise ValueError(_overflow_message(frame, sel.boxes.shape[0], frame_ignore_count(frame),
                                           params))
    n, d = sel.keep.size, sel.ignore.shape[0]
    return {
        "boxes": T.pad_rows(place(sel.boxes[sel.keep]), params.max_boxes, 0.0),
        "labels": T.pad_rows(np.asarray(frame.labels, np.int32)[sel.keep], params.max_boxes,
                             -1),
        "distances": T.pad_rows(
            np.asarray(frame.distances, np.float32)[sel.keep], params.max_boxes, 0.0
        ),
        "box_valid": np.arange(params.max_boxes) < n,
        "ignore_boxes": T.pad_rows(place(sel.ignore), params.max_ignore, 0.0),
        "ignore_valid": np.arange(params.max_ignore) < d,
    }


@dataclasses.dataclass(frozen=True)
class TargetSelection:
    """Which of a frame's boxes fill the fixed target slots (original pixels).

    boxes [N, 4] all objects; keep [n] indices of the objects kept as targets (n <=
    max_boxes, original order); ignore [d, 4] the ignore regions kept (d <= max_ignore):
    DontCare regions and objects beyond max_boxes, the largest first chosen, original order
    (DontCare first).
    """

    boxes: np.ndarray
    keep: np.ndarray
    ignore: np.ndarray
    boxes_dropped: int  # objects beyond max_boxes
    boxes_to_ignore: int  # of those, kept as ignore regions
    ignore_dropped: int  # ignore regions (DontCare + overflow objects) without a slot


def frame_ignore_count(frame: FrameAnnotation) -> int:
    return int(np.asarray(frame.ignore_boxes).reshape(-1, 4).shape[0])


def select_targets(frame: FrameAnnotation, params: PipelineParams) -> TargetSelection:
    """The overflow rule of the module docstring, on the annotation alone (no image)."""
    boxes = np.asarray(frame.boxes, np.float32).reshape(-1, 4)
    keep = T.select_largest(boxes, params.max_boxes)
    beyond = np.setdiff1d(np.arange(boxes.shape[0]), keep)
    dontcare = np.asarray(frame.ignore_boxes, np.float32).reshape(-1, 4)
    candidates = np.concatenate([dontcare, boxes[beyond]], axis=0)
    slots = T.select_largest(candidates, params.max_ignore)
    return TargetSelection(
        boxes=boxes,
        keep=keep,
        ignore=candidates[slots],
        boxes_dropped=int(beyond.size),
        boxes_to_ignore=int(np.count_nonzero(slots >= dontcare.shape[0])),
        ignore_dropped=int(candidates.shape[0] - slots.size),
    )


def ignore_slots_needed(frames: Sequence[FrameAnnotation], max_boxes: int) -> int:
    """The most ignore regions one of `frames` has: its DontCare regions plus its objects
    beyond `max_boxes` (0 for no frames)."""
    return max((frame_ignore_count(f) + max(np.asarray(f.boxes).reshape(-1, 4).shape[0]
                                            - max_boxes, 0) for f in frames), default=0)


def fit_ignore_slots(frames: Sequence[FrameAnnotation], params: PipelineParams
                     ) -> PipelineParams:
    """`params` with max_ignore raised to what `frames` need, so that no ignore region (and
    no object beyond max_boxes) is left without a slot and its anchors never train as
    background; unchanged when they fit (the configured shapes, bit for bit)."""
    need = ignore_slots_needed(frames, params.max_boxes)
    return params if need <= params.max_ignore else dataclasses.replace(params, max_ignore=need)


def _overflow_message(
    frame: FrameAnnotation, n_boxes: int, n_ignore: int, params: PipelineParams
) -> str:
    return (
        f"frame {frame.frame_id!r} ({frame.image_path}) has {n_boxes} objects and {n_ignore}"
        f" ignore regions; data.max_boxes={params.max_boxes}, data.max_ignore="
        f"{params.max_ignore} (strict mode; raise the limits, or disable strict to keep the"
        " largest boxes as targets, the rest as ignore regions, and count them)"
    )


def load_example(
    frame: FrameAnnotation,
    data_cfg: DataConfig | PipelineParams,
    rng: np.random.Generator | None = None,
    train: bool = False,
    *,
    index: int = -1,
    strict: bool = False,
) -> Example:
    """Decodes, transforms and pads one frame into the element contract (module docstring).

    train=True applies the configured augmentation drawn from `rng` (required then);
    train=False is the deterministic evaluation transform. Raises DataFormatError when the
    image cannot be decoded or its size disagrees with `frame.image_size`.
    """
    params = PipelineParams.from_config(data_cfg, strict=strict)
    if train and rng is None:
        raise ValueError("load_example(train=True) needs an rng for the augmentation")
    aug = Augmentation.draw(rng, params) if train else Augmentation()

    bgr = T.decode_image_bgr(frame.image_path)
    h, w = bgr.shape[:2]
    if (h, w) != tuple(int(s) for s in frame.image_size):
        raise DataFormatError(
            frame.image_path,
            0,
            "image_size",
            f"annotation says {tuple(frame.image_size)} (h, w) but the image is {(h, w)}",
        )
    scale = T.resize_scale(
        h, w, params.min_side, params.max_side, params.canvas, jitter=aug.scale_jitter
    )
    new_h, new_w = T.resized_size(h, w, scale, params.canvas)
    # Resize before the colour conversion: both are per-pixel/per-channel, so the order
    # does not change the result and the conversion runs on the smaller image.
    rgb = T.bgr_to_rgb(T.resize_image(bgr, (new_h, new_w)))
    if aug.hflip:
        rgb = T.hflip_image(rgb)
    pixels = T.photometric_jitter(rgb, aug.photometric) if aug.photometric else rgb

    example = {"image": T.normalize_into(pixels, params.canvas)}
    example.update(_targets(frame, params, scale, new_w if aug.hflip else None))
    example["scale"] = np.asarray(scale, np.float32)
    # the pinhole camera of the network input: the resize scales the focal length too
    example["focal"] = np.asarray((frame_focal(frame) or 0.0) * scale, np.float32)
    example["image_size"] = np.asarray((h, w), np.int32)
    example["index"] = np.asarray(index, np.int32)
    example["valid"] = np.asarray(True)
    return example


def padding_example(data_cfg: DataConfig | PipelineParams) -> Example:
    """An all-padding element (valid=False, index=-1, scale=1, focal=0, image_size=canvas)."""
    params = PipelineParams.from_config(data_cfg)
    canvas_h, canvas_w = params.canvas
    return {
        "image": np.zeros((canvas_h, canvas_w, 3), np.float32),
        "boxes": np.zeros((params.max_boxes, 4), np.float32),
        "labels": np.full((params.max_boxes,), -1, np.int32),
        "distances": np.zeros((params.max_boxes,), np.float32),
        "box_valid": np.zeros((params.max_boxes,), bool),
        "ignore_boxes": np.zeros((params.max_ignore, 4), np.float32),
        "ignore_valid": np.zeros((params.max_ignore,), bool),
        "scale": np.asarray(1.0, np.float32),
        "focal": np.asarray(0.0, np.float32),
        "image_size": np.asarray((canvas_h, canvas_w), np.int32),
        "index": np.asarray(-1, np.int32),
        "valid": np.asarray(False),
    }


# --------------------------------------------------------------------------- overflow stats


@dataclasses.dataclass(frozen=True)
class OverflowStats:
    """What the fixed target sizes do to a frame list (no image is decoded), summed over
    the frames' `select_targets`."""

    frames: int
    frames_over: int  # frames with objects beyond max_boxes or regions beyond max_ignore
    boxes_dropped: int  # objects beyond max_boxes: not positives (ignored where a slot is)
    boxes_to_ignore: int  # of those, kept as ignore regions
    ignore_dropped: int  # ignore regions (DontCare + overflow objects) without a slot
    max_objects: int
    max_ignore_regions: int  # most DontCare regions in one frame
    ignore_slots: int = 0  # the slots the counts are for (a dataset of these frames has them)

    def message(self, data_cfg: DataConfig | PipelineParams) -> str:
        """One line for the training log, '' when nothing overflows."""
        if not self.frames_over:
            return ""
        parts = []
        if self.boxes_dropped:
            every = "all" if self.boxes_to_ignore == self.boxes_dropped else \
                f"{self.boxes_to_ignore} of them"
            parts.append(f"{self.boxes_dropped} objects beyond data.max_boxes="
                         f"{data_cfg.max_boxes} are not targets; {every} are ignore regions"
                         + (", never background" if every == "all" else ""))
        if self.ignore_slots > data_cfg.max_ignore:
            parts.append(f"the ignore slots are raised from data.max_ignore="
                         f"{data_cfg.max_ignore} to {self.ignore_slots} (the most one frame "
                         "needs), so every ignore region has one")
        if self.ignore_dropped:
            parts.append(f"{self.ignore_dropped} ignore regions do not fit data.max_ignore="
                         f"{data_cfg.max_ignore} and their anchors can train as background "
                         "(raise data.max_ignore to keep them)")
        return f"note: in {self.frames_over} of {self.frames} frames, " + "; ".join(parts)


def overflow_stats(
    frames: Sequence[FrameAnnotation], data_cfg: DataConfig | PipelineParams, *,
    fit: bool = True,
) -> OverflowStats:
    """Counts the objects beyond max_boxes over `frames`, and the ignore regions without a
    slot: with `fit`, in the slots a dataset of these frames has (`fit_ignore_slots`: none
    left out), else in the given max_ignore. frames_over: frames beyond the given limits."""
    given = PipelineParams.from_config(data_cfg)
    params = fit_ignore_slots(frames, given) if fit else given
    sel = [select_targets(f, params) for f in frames]
    over = sel if params == given else [select_targets(f, given) for f in frames]
    return OverflowStats(
        frames=len(frames),
        frames_over=sum(1 for s in over if s.boxes_dropped or s.ignore_dropped),
        boxes_dropped=sum(s.boxes_dropped for s in sel),
        boxes_to_ignore=sum(s.boxes_to_ignore for s in sel),
        ignore_dropped=sum(s.ignore_dropped for s in sel),
        max_objects=max((s.boxes.shape[0] for s in sel), default=0),
        max_ignore_regions=max((frame_ignore_count(f) for f in frames), default=0),
        ignore_slots=params.max_ignore,
    )


def _check_strict(frames: Sequence[FrameAnnotation], params: PipelineParams) -> None:
    # Fail at build time, in the main process, rather than in a worker mid-run.
    if not params.strict:
        return
    for frame in frames:
        n_b, n_i = frame.boxes.reshape(-1, 4).shape[0], frame.ignore_boxes.reshape(-1, 4).shape[0]
        if n_b > params.max_boxes or n_i > params.max_ignore:
            raise ValueError(_overflow_message(frame, n_b, n_i, params))


# ---------------------------------------------------------------- picklable grain callables


class _TrainTransform:
    """random_map transform: frame index + per-element rng -> augmented element.

    A top-level class (not a closure) so mp_prefetch can pickle it into spawned workers.
    """

    def __init__(self, frames: Sequence[FrameAnnotation], params: PipelineParams):
        self.frames = list(frames)
        self.params = params

    def __call__(self, index: int, rng: np.random.Generator) -> Example:
        return load_example(self.frames[index], self.params, rng, train=True, index=int(index))


class _EvalTransform:
    """map transform: index -> element; indices past the frame list give padding."""

    def __init__(self, frames: Sequence[FrameAnnotation], params: PipelineParams):
        self.frames = list(frames)
        self.params = params

    def __call__(self, index: int) -> Example:
        if index >= len(self.frames):
            return padding_example(self.params)
        return load_example(self.frames[index], self.params, index=int(index))


def _read_options(threads: int, buffer: int) -> grain.ReadOptions:
    return grain.ReadOptions(num_threads=threads, prefetch_buffer_size=buffer if threads else 0)


# -------------------------------------------------------------------------------- datasets


def build_train_dataset(
    frames: Sequence[FrameAnnotation],
    data_cfg: DataConfig | PipelineParams,
    *,
    seed: int,
    batch_size: int,
    shard_index: int = 0,
    shard_count: int = 1,
    strict: bool = False,
    read_threads: int = DEFAULT_READ_THREADS,
    read_buffer: int = DEFAULT_READ_BUFFER,
) -> grain.IterDataset:
    """Infinite, shuffled (reshuffled every epoch), augmented, batched training stream.

    Every batch is full (drop_remainder; the stream never ends, epochs run together). With
    shard_count > 1 (one shard per process), `batch_size` is the per-process size b and
    batch k of shard s holds elements (k * shard_count + s) * b ... + b - 1 of the one
    global shuffled stream: the shards' batches k, stacked in shard order, are exactly
    batch k of a single process with batch_size b * shard_count (rows, order and
    augmentations, which are keyed by the global position). read_threads/read_buffer:
    thread prefetch per process, counted in batches.
    """
    if not frames:
        raise ValueError("build_train_dataset: the frame list is empty")
    if batch_size < 1:
        raise ValueError(f"batch_size={batch_size} must be >= 1")
    if not 0 <= shard_index < shard_count:
        raise ValueError(f"need 0 <= shard_index < shard_count, got {shard_index}/{shard_count}")
    params = PipelineParams.from_config(data_cfg, strict=strict)
    _check_strict(frames, params)
    params = fit_ignore_slots(frames, params)  # a slot for every ignore region
    ds = (
        grain.MapDataset.range(len(frames))
        .seed(seed)
        .shuffle()
        .repeat()  # reseed_each_epoch: new order and new augmentations every epoch
        .random_map(_TrainTransform(frames, params))
    )
    # grain's own batching: np.stack of every field (all elements share shapes and dtypes:
    # targets are padded per element), into shared memory when workers prefetch.
    ds = ds.batch(batch_size, drop_remainder=True)
    if shard_count > 1:
        # Every shard_count-th batch: consecutive rows per process, so the global batch is
        # the single-process batch in the same order (and the stream is infinite, so the
        # batches never run out unevenly).
        ds = ds[shard_index::shard_count]
    # Batching on the MapDataset side means mp_prefetch hands out whole batches
    # (worker w builds batches w::N), so the output does not depend on the worker count.
    return ds.to_iter_dataset(_read_options(read_threads, read_buffer))


def build_eval_dataset(
    frames: Sequence[FrameAnnotation],
    data_cfg: DataConfig | PipelineParams,
    *,
    batch_size: int,
    strict: bool = False,
    read_threads: int = DEFAULT_READ_THREADS,
    read_buffer: int = DEFAULT_READ_BUFFER,
) -> grain.IterDataset:
    """One pass over `frames` in order, no augmentation; ceil(n / B) batches.

    The last batch is filled up to B with padding elements (valid=False, index=-1), so
    every batch has the same shape and every frame appears exactly once.
    """
    if batch_size < 1:
        raise ValueError(f"batch_size={batch_size} must be >= 1")
    params = PipelineParams.from_config(data_cfg, strict=strict)
    _check_strict(frames, params)
    params = fit_ignore_slots(frames, params)  # as training does, from these frames
    padded = -(-len(frames) // batch_size) * batch_size
    ds = (
        grain.MapDataset.range(padded)
        .map(_EvalTransform(frames, params))
        .batch(batch_size, drop_remainder=True)
    )
    return ds.to_iter_dataset(_read_options(read_threads, read_buffer))


def _worker_init(worker_index: int, worker_count: int) -> None:
    # Workers are the parallelism; OpenCV's own thread pool would only oversubscribe.
    del worker_index, worker_count
    cv2.setNumThreads(1)


def make_iterator(
    dataset: grain.IterDataset, workers: int = 0, buffer: int = 2
) -> grain.DatasetIterator:
    """An iterator over `dataset`, prefetched by `workers` spawned processes when > 0.

    buffer: batches buffered per worker. The output is identical for any worker count.
    The iterator has get_state()/set_state(); a state is only valid for an iterator with
    the same worker count. Call `.close()` (if present) to stop workers early.
    """
    if workers < 0:
        raise ValueError(f"workers={workers} must be >= 0")
    if workers > 0:
        dataset = dataset.mp_prefetch(
            grain.MultiprocessingOptions(num_workers=workers, per_worker_buffer_size=buffer),
            worker_init_fn=_worker_init,
        )
    return iter(dataset)
