"""Where each image's focal length comes from, for a camera-aware model (`model.camera_aware`,
the math is in `distinajax.camera`).

Sources, first found wins (pixels of the original image; horizontal focal, KITTI P2[0, 0]):
- `FrameAnnotation.focal`: the CSV format's optional 8th column `focal`;
- the frame's KITTI calib file: P2[0, 0] (synthetic scenes write one too);
- a JSON sidecar next to the image, `<image stem>.json` holding {"focal": F} (e.g.
  frame.png -> frame.json; `read_sidecar_focal`); predict.py's `--focal F` comes first;
- `data.default_focal` when set: every frame that needs it is counted and reported.
Otherwise a camera-aware model refuses the frame, naming the file and what to add: never a
silent default. Plain models read none of this.

The pipeline multiplies the focal by the resize factor it applied (scale augmentation
included), so the batch's `focal` [B] is in pixels of the network input. The reference
focal f_ref (`reference_focal`) is in the same pixels: `model.reference_focal`, or by default
KITTI's 721.5377 px times the resize of a 375x1242 KITTI frame to `data.canvas`, so that a
KITTI-calibrated image has focal scale 1 and raw outputs stay metres.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from distinajax.data.records import DataFormatError, DatasetError, FrameAnnotation
from distinajax.data.transforms import resize_scale

KITTI_FOCAL = 721.5377  # px: P2[0, 0] of KITTI's 2011_09_26 calibration (the synthetic P2)
KITTI_IMAGE_SIZE = (375, 1242)  # (h, w) of most KITTI frames


def reference_focal(model_cfg: Any, data_cfg: Any) -> float:
    """f_ref in pixels of the network input (module docstring)."""
    if model_cfg.reference_focal:
        return float(model_cfg.reference_focal)
    h, w = KITTI_IMAGE_SIZE
    return KITTI_FOCAL * resize_scale(h, w, data_cfg.min_side, data_cfg.max_side,
                                      tuple(data_cfg.canvas))


def check_focal(value: Any, path: str, line: int, field: str = "focal") -> float:
    """A focal length as given in a file or on the command line -> float px, or
    DataFormatError(path, line, field) when it is not a positive finite number."""
    try:
        f = float(value)
    except (TypeError, ValueError):
        raise DataFormatError(path, line, field,
                              f"{value!r} is not a number (focal length in pixels)") from None
    if not (math.isfinite(f) and f > 0):
        raise DataFormatError(path, line, field, f"{value!r}: a focal length must be a "
                              "positive number of pixels")
    return f


def frame_focal(frame: FrameAnnotation) -> float | None:
    """The frame's focal length in original-image pixels, or None when it has none."""
    if frame.focal is not None:
        return float(frame.focal)
    if frame.calib_p2 is not None:
        return float(frame.calib_p2[0, 0])
    return None


def sidecar_path(image_path: str | Path) -> Path:
    """The JSON sidecar of an image: the same path with the suffix .json."""
    return Path(image_path).with_suffix(".json")


def read_sidecar_focal(image_path: str | Path) -> float | None:
    """{"focal": F} from the image's sidecar (`sidecar_path`); None when there is no
    sidecar. A sidecar that is there but unreadable, not JSON or without a valid "focal"
    is a DataFormatError naming it (never skipped silently)."""
    path = sidecar_path(image_path)
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise DataFormatError(str(path), 0, "focal", f"cannot read the sidecar as JSON "
                              f"({e}); write {{\"focal\": <pixels>}}") from None
    if not isinstance(data, dict) or "focal" not in data:
        raise DataFormatError(str(path), 0, "focal", "the sidecar has no \"focal\" key; "
                              "write {\"focal\": <pixels of this image>}")
    return check_focal(data["focal"], str(path), 0)


def missing_focal_message(frame: FrameAnnotation) -> str:
    return (f"{frame.image_path}: frame {frame.frame_id!r} has no focal length, which "
            "model.camera_aware=true needs for every image: add its KITTI calib file "
            "(calib/<id>.txt with P2), a `focal` column in the CSV annotations or a sidecar "
            f"{sidecar_path(frame.image_path).name} with {{\"focal\": <pixels>}}, or set "
            "data.default_focal=<pixels> to use one value for such frames (they are counted)")


@dataclasses.dataclass(frozen=True)
class FocalReport:
    frames: int
    defaulted: int  # frames that took data.default_focal

    def message(self, default_focal: float) -> str:
        if not self.defaulted:
            return ""
        return (f"note: {self.defaulted} of {self.frames} frames have no focal length and use "
                f"data.default_focal={default_focal:g} px")


def require_focals(
    frames: Sequence[FrameAnnotation],
    config: Any,
    log: Callable[[str], None] | None = None,
) -> list[FrameAnnotation]:
    """For a camera-aware `config`: frames with a focal each (from the CSV column or calib,
    else the image's JSON sidecar, else data.default_focal, counted and logged); a frame
    with none is a DatasetError naming its image. A plain model's frames come back
    unchanged (no sidecar is read)."""
    frames = list(frames)
    if not config.model.camera_aware:
        return frames
    default = float(config.data.default_focal)
    out, defaulted = [], 0
    for frame in frames:
        if frame_focal(frame) is None:
            sidecar = read_sidecar_focal(frame.image_path)
            if sidecar is None and not default:
                raise DatasetError(missing_focal_message(frame))
            frame = dataclasses.replace(frame, focal=sidecar or default)
            defaulted += sidecar is None
        out.append(frame)
    text = FocalReport(len(frames), defaulted).message(default)
    if text and log:
        log(text)
    return out
