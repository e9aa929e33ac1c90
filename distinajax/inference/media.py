"""Images, folders, globs and videos through a `Predictor`: the inputs predict.py names,
the pictures and videos it paints and the JSON lines it logs (its command line is
`distinajax.commands.predict`).

INPUTS are image files, folders (their images and videos, not recursive), glob patterns
("frames/*.png", quoted) or video files (.mp4, .avi, .mov, .mkv). For each image an
annotated copy `<stem>_pred<suffix>` is written to DIR; for each video an annotated
`<stem>_pred.mp4` (codec mp4v, the source's frame rate). DIR/predictions.jsonl gets one JSON
object per image or video frame:

    {"source": path, "kind": "image" | "video", "frame": index (0 for images),
     "height": h, "width": w, "output": annotated file,
     "detections": [{"box": [x1, y1, x2, y2] original px, "class": name, "label": id,
                     "score": s, "distance": metres, "level": FPN level,
                     "sigma": metres (only with model.distance_uncertainty: the Laplace
                     scale b or the Gaussian s)}, ...],
     "ground_truth": [...]  (with --show-gt, when ../label_2/<stem>.txt exists),
     "focal": px of the original image (only for a model.camera_aware run)}

A camera-aware run (`model.camera_aware`) needs each input's focal length in pixels of the
file as given: `--focal F` for all inputs, else a JSON sidecar `<stem>.json` beside the file
({"focal": F}), else the KITTI calib `../calib/<stem>.txt` (P2[0, 0]), else the run's
data.default_focal when set (counted). An input with none is refused before any work,
naming the file and these options. Plain runs read none of them.

The network sees exactly what evaluation feeds it: `pipeline.preprocess_image` (resize,
ImageNet normalisation, zero padding to the run's canvas) on RGB pixels, video frames
included. Images go through the jitted model in batches of the run's eval batch size (the
last batch padded), then the device decode (`make_decode_fn`) and the NMS that `evaluate.py`
uses: on the device (`distinajax.nms`) or on the host (`to_detections`), as eval.nms or
--nms says. Nothing opens a window.
"""

from __future__ import annotations

import glob
import json
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import IO, Any

import cv2
import numpy as np

from distinajax.data.focal_sources import check_focal
from distinajax.data.images import link_problem
from distinajax.files import atomic_write_bytes
from distinajax.inference.detections import Detections, GroundTruth
from distinajax.inference.draw import draw_detections
from distinajax.inference.predictor import (
    Predictor,
    chunks,
    detection_records,
    ground_truth_records,
)
from distinajax.inference.predictor import r as _r

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv")
DEFAULT_FPS = 10.0  # when a video does not report its frame rate


# ------------------------------------------------------------------------------- inputs


def is_image(path: Path) -> bool:
    return path.suffix.lower() in IMAGE_SUFFIXES


def is_video(path: Path) -> bool:
    return path.suffix.lower() in VIDEO_SUFFIXES


def collect_inputs(inputs: Sequence[str]) -> list[Path]:
    """Expands files, folders and glob patterns into a list of image/video paths.

    Order: as given, folders and globs sorted; duplicates dropped. Raises FileNotFoundError
    for an input that names nothing (or a symlink that leads to no file), ValueError for a
    file of an unknown kind. A folder's image or video link that leads to no file is kept,
    so that reading it reports it by name.
    """
    out: list[Path] = []
    seen: set[Path] = set()

    def add(path: Path) -> None:
        key = path.absolute() if link_problem(path) else path.resolve()  # a loop: no target
        if key not in seen:
            seen.add(key)
            out.append(path)

    for item in inputs:
        path = Path(item).expanduser()
        problem = link_problem(path)
        if problem:
            raise FileNotFoundError(f"{path}: {problem}")
        if path.is_dir():
            for p in sorted(path.iterdir()):
                if (p.is_file() or p.is_symlink()) and (is_image(p) or is_video(p)):
                    add(p)
        elif path.is_file():
            if not (is_image(path) or is_video(path)):
                raise ValueError(f"{path}: not an image ({', '.join(IMAGE_SUFFIXES)}) or a "
                                 f"video ({', '.join(VIDEO_SUFFIXES)})")
            add(path)
        else:
            matches = [Path(m) for m in sorted(glob.glob(str(path), recursive=True))]
            matches = [m for m in matches if m.is_file() and (is_image(m) or is_video(m))]
            if not matches:
                raise FileNotFoundError(f"{item}: no such file or folder, and no image or "
                                        "video matches it as a pattern")
            for m in matches:
                add(m)
    return out


def unreadable_image(path: Path) -> str:
    """Why an image could not be read: the symlink's problem, or that it does not decode."""
    return link_problem(path) or "cannot read or decode the image"


def read_image_bgr(path: Path) -> np.ndarray | None:
    """[h, w, 3] uint8 BGR, or None when the file cannot be decoded."""
    try:
        data = np.fromfile(path, np.uint8)  # cv2.imread mishandles non-ASCII paths
    except OSError:
        return None
    image = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    return image if image is not None and image.size else None


def write_image(path: Path, image_bgr: np.ndarray) -> None:
    ok, buf = cv2.imencode(path.suffix or ".png", image_bgr)
    if not ok:
        raise OSError(f"cannot encode {path}")
    atomic_write_bytes(path, buf.tobytes())


def kitti_label_path(image_path: Path) -> Path:
    """ROOT/image_2/ID.png -> ROOT/label_2/ID.txt (the KITTI layout)."""
    return image_path.parent.parent / "label_2" / f"{image_path.stem}.txt"


def load_ground_truth(image_path: Path, image_size: tuple[int, int], config: Any
                      ) -> GroundTruth | None:
    """The KITTI label next to an image as GroundTruth (None when there is none). Objects
    that fail to parse are left out (collect mode)."""
    from distinajax.data.kitti import parse_label_text

    label = kitti_label_path(image_path)
    if not label.is_file():
        return None
    dc = config.data
    boxes, labels, dists, ignore = parse_label_text(
        label.read_bytes(), label, classes=dc.classes, class_map=dc.class_map,
        distance_target=dc.distance_target, image_size=image_size, on_error="collect",
    )  # fmt: skip
    return GroundTruth(boxes, labels, dists, ignore)


def frame_record(
    source: Path, kind: str, frame: int, image_shape: tuple[int, ...], det: Detections,
    class_names: Sequence[str], output: Path | None, gt: GroundTruth | None = None,
    focal: float | None = None,
) -> dict[str, Any]:
    rec: dict[str, Any] = {
        "source": str(source),
        "kind": kind,
        "frame": int(frame),
        "height": int(image_shape[0]),
        "width": int(image_shape[1]),
        "output": None if output is None else str(output),
        "detections": detection_records(det, class_names),
    }
    if gt is not None:
        rec["ground_truth"] = ground_truth_records(gt, class_names)
    if focal is not None:
        rec["focal"] = _r(focal, 4)
    return rec


class OutputNames:
    """Unique output names in one folder: `<stem>_pred<suffix>`, then `_pred_1`, ...; a
    name already on disk (an earlier run's output) is skipped, never overwritten."""

    def __init__(self, out_dir: Path):
        self.out_dir = out_dir
        self.used: set[str] = set()

    def __call__(self, source: Path, suffix: str) -> Path:
        base, k = f"{source.stem}_pred", 0
        name = f"{base}{suffix}"
        while name in self.used or (self.out_dir / name).exists():
            k += 1
            name = f"{base}_{k}{suffix}"
        self.used.add(name)
        return self.out_dir / name


def predictions_file(out_dir: Path, names: OutputNames, name: str,
                     log: Callable[[str], None] = print) -> Path:
    """out_dir/name for the JSON lines, or `<stem>_1<suffix>`, `_2`, ... when an earlier run's
    file (or an output `names` gave out) holds that name: never overwritten (logged)."""
    path = names(Path(name), Path(name).suffix or ".jsonl")
    path = path.with_name(path.name.replace("_pred", "", 1))
    if path.exists() or path.name != name:
        k = 1
        stem, suffix = Path(name).stem, Path(name).suffix or ".jsonl"
        while (out_dir / f"{stem}_{k}{suffix}").exists():
            k += 1
        path = out_dir / f"{stem}_{k}{suffix}"
        log(f"note: {out_dir / name} exists (an earlier run); writing {path}")
    return path


# ------------------------------------------------------------------------------- drivers


def predict_images(
    predictor: Predictor, paths: Sequence[Path], jsonl: IO[str], names: OutputNames,
    *, show_gt: bool = False, log: Callable[[str], None] = print,
    focals: dict[Path, float | None] | None = None,
) -> tuple[int, int, list[str]]:
    """-> (images done, detections, errors). One JSONL line and one picture per image.
    focals: each path's focal length (px), for a camera-aware run (`resolve_focals`)."""
    focals = focals or {}
    done = n_det = 0
    errors: list[str] = []
    for chunk in chunks(paths, predictor.batch_size):
        loaded = []
        for p in chunk:
            bgr = read_image_bgr(p)
            if bgr is None:
                errors.append(f"{p}: {unreadable_image(p)}")
                log(f"warning: {errors[-1]}; skipped")
                continue
            loaded.append((p, bgr))
        if not loaded:
            continue
        f = [focals.get(p) for p, _ in loaded] if predictor.camera_aware else None
        dets = predictor.predict_batch([cv2.cvtColor(b, cv2.COLOR_BGR2RGB) for _, b in loaded],
                                       f)
        for (p, bgr), det in zip(loaded, dets, strict=True):
            gt = load_ground_truth(p, bgr.shape[:2], predictor.config) if show_gt else None
            out_path = names(p, p.suffix.lower())
            write_image(out_path, draw_detections(bgr, det, predictor.class_names,
                                                  ground_truth=gt))
            rec = frame_record(p, "image", 0, bgr.shape, det, predictor.class_names, out_path, gt,
                               focals.get(p))
            jsonl.write(json.dumps(rec, allow_nan=False) + "\n")
            done += 1
            n_det += len(det)
    return done, n_det, errors


def _video_frames(cap: cv2.VideoCapture, max_frames: int) -> Iterator[np.ndarray]:
    n = 0
    while not max_frames or n < max_frames:
        ok, frame = cap.read()
        if not ok:
            return
        n += 1
        yield frame


def predict_video(
    predictor: Predictor, path: Path, out_path: Path, jsonl: IO[str], *, max_frames: int = 0,
    focal: float | None = None,
) -> tuple[int, int]:
    """Annotates every frame of a video into `out_path` (mp4v) -> (frames, detections)."""
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise OSError(f"{path}: OpenCV cannot open the video")
    fps = cap.get(cv2.CAP_PROP_FPS)
    fps = fps if fps and np.isfinite(fps) and fps > 0 else DEFAULT_FPS
    writer: cv2.VideoWriter | None = None
    index = n_det = 0
    try:
        for chunk in chunks(_video_frames(cap, max_frames), predictor.batch_size):
            # Frames come BGR from OpenCV; the network was trained on RGB.
            dets = predictor.predict_batch([cv2.cvtColor(f, cv2.COLOR_BGR2RGB) for f in chunk],
                                           None if focal is None else [focal] * len(chunk))
            for frame, det in zip(chunk, dets, strict=True):
                if writer is None:
                    h, w = frame.shape[:2]
                    writer = cv2.VideoWriter(str(out_path), cv2.VideoWriter_fourcc(*"mp4v"),
                                             fps, (w, h))
                    if not writer.isOpened():
                        raise OSError(f"{out_path}: OpenCV cannot write an mp4v video")
                writer.write(draw_detections(frame, det, predictor.class_names))
                rec = frame_record(path, "video", index, frame.shape, det,
                                   predictor.class_names, out_path, focal=focal)
                jsonl.write(json.dumps(rec, allow_nan=False) + "\n")
                index += 1
                n_det += len(det)
    finally:
        cap.release()
        if writer is not None:
            writer.release()
    return index, n_det


def resolve_focals(predictor: Predictor, paths: Sequence[Path], given: str | None
                   ) -> dict[Path, float | None]:  # fmt: skip
    """Each input's focal length for a camera-aware run ({} for a plain one). Raises
    DataFormatError for a bad --focal or sidecar and ValueError naming the first inputs
    without a focal length and the ways to give one."""
    if not predictor.camera_aware:
        return {}
    value = None if given is None else check_focal(given, "--focal", 0, "--focal")
    focals = {p: predictor.input_focal(p, value) for p in paths}
    missing = [str(p) for p, f in focals.items() if f is None]
    if missing:
        more = f" and {len(missing) - 3} more" if len(missing) > 3 else ""
        raise ValueError(
            f"{', '.join(missing[:3])}{more}: no focal length, which this camera-aware run "
            "(model.camera_aware) needs: pass --focal PIXELS, write a sidecar "
            f"{Path(missing[0]).with_suffix('.json').name} with {{\"focal\": PIXELS}} beside "
            "the file, or retrain with data.default_focal")
    return focals
