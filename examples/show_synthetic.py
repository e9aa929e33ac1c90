"""Renders a few synthetic KITTI-format frames and saves them as a picture grid.

Each frame shows its labelled 2D boxes (green: fully visible, yellow: partly occluded,
orange: largely occluded, grey: DontCare) with class and distance z.

    python examples/show_synthetic.py [--seed 16] [--first 0] [--out PATH.png]

The default output is docs/images/synthetic_scenes.png.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from distinajax.data.synthetic import render_frame

COLORS = {0: (60, 220, 60), 1: (0, 220, 255), 2: (0, 140, 255)}  # BGR, by occlusion code
DONTCARE = (170, 170, 170)


def annotate(image: np.ndarray, labels: list, scale: float) -> np.ndarray:
    """Downscales a frame [H, W, 3] and draws its labels on the small copy."""
    small = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    for lab in labels:
        x1, y1, x2, y2 = (round(v * scale) for v in lab.box)
        if lab.type == "DontCare":
            cv2.rectangle(small, (x1, y1), (x2, y2), DONTCARE, 1, cv2.LINE_AA)
            continue
        color = COLORS[lab.occluded]
        cv2.rectangle(small, (x1, y1), (x2, y2), color, 1, cv2.LINE_AA)
        text = f"{lab.type[:3]} {lab.loc[2]:.1f}m"
        (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.36, 1)
        ty = y1 - 3 if y1 - th - 4 >= 0 else y2 + th + 3
        cv2.rectangle(small, (x1, ty - th - 2), (x1 + tw + 2, ty + 2), (0, 0, 0), -1)
        cv2.putText(small, text, (x1 + 1, ty), cv2.FONT_HERSHEY_SIMPLEX, 0.36, color, 1,
                    cv2.LINE_AA)  # fmt: skip
    return small


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=16)
    ap.add_argument("--first", type=int, default=0, help="index of the first frame shown")
    ap.add_argument("--rows", type=int, default=3)
    ap.add_argument("--cols", type=int, default=2)
    ap.add_argument("--scale", type=float, default=0.5)
    ap.add_argument("--out", default="docs/images/synthetic_scenes.png")
    args = ap.parse_args()
    tiles = []
    for k in range(args.rows * args.cols):
        image, labels, _ = render_frame(args.seed, args.first + k)
        tiles.append(annotate(image, labels, args.scale))
    pad = 4
    h, w = tiles[0].shape[:2]
    grid = np.full((args.rows * (h + pad) - pad, args.cols * (w + pad) - pad, 3), 255, np.uint8)
    for k, tile in enumerate(tiles):
        r, c = divmod(k, args.cols)
        grid[r * (h + pad) : r * (h + pad) + h, c * (w + pad) : c * (w + pad) + w] = tile
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), grid, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(f"wrote {out} ({grid.shape[1]}x{grid.shape[0]}, {out.stat().st_size / 1e6:.2f} MB)")


if __name__ == "__main__":
    main()
