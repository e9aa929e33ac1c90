"""Writing a set to disk: frame files, the manifest, folder ownership and the cache check.

DIR/image_2/XXXXXX.png, DIR/label_2/XXXXXX.txt, DIR/calib/XXXXXX.txt, DIR/{train,val,test}.txt
and DIR/synthetic.json, the manifest: written first with "complete": false, rewritten last as
complete (see `is_complete`); it lists every file the generator wrote. DIR must be new, empty
or made by the generator: a folder holding any other file is refused before anything is
written (`check_output_folder`), and only files listed in the manifest are ever replaced or
deleted.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from distinajax.data.records import DatasetError
from distinajax.data.splits import make_split, write_split
from distinajax.data.synthetic.camera import KITTI, Camera, calib_text
from distinajax.data.synthetic.layout import load_kitti_layouts, object_mix
from distinajax.data.synthetic.render import render_frame
from distinajax.data.synthetic.scene import SceneObject

GENERATOR_VERSION = 2  # bump when frames or labels change: older caches are then regenerated
MANIFEST = "synthetic.json"
GENERATOR = "distinajax.data.synthetic"  # the manifest's mark of who wrote the folder


# Huffman-only PNG with the SUB filter: sensor noise defeats LZ matching anyway, and this
# encodes 2-4x faster than the defaults at about KITTI's file size (~650 KB a frame).
PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY,
              cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY, cv2.IMWRITE_PNG_FILTER,
              cv2.IMWRITE_PNG_FILTER_SUB]


def frame_id(index: int) -> str:
    return f"{index:06d}"


def _write_frame(out: Path, seed: int, index: int, layout: Sequence[SceneObject] | None,
                 camera: Camera = KITTI, mix: str = "kitti") -> dict[str, Any]:  # fmt: skip
    image, labels, _ = render_frame(seed, index, layout, camera, object_mix(mix))
    fid = frame_id(index)
    ok, png = cv2.imencode(".png", image, PNG_PARAMS)
    if not ok:
        raise RuntimeError(f"PNG encoding failed for frame {fid}")
    (out / "image_2" / f"{fid}.png").write_bytes(png.tobytes())
    text = "".join(lab.line() + "\n" for lab in labels)
    (out / "label_2" / f"{fid}.txt").write_text(text, encoding="utf-8")
    (out / "calib" / f"{fid}.txt").write_text(calib_text(camera), encoding="utf-8")
    return {
        "classes": [lab.type for lab in labels],
        "z": [lab.loc[2] for lab in labels if lab.type != "DontCare"],
    }


def _write_chunk(args: tuple[str, int, list[int], list | None, Camera, str]
                 ) -> list[dict[str, Any]]:  # fmt: skip
    out, seed, indices, layouts, camera, mix = args
    cv2.setNumThreads(1)
    return [_write_frame(Path(out), seed, i, None if layouts is None else layouts[j], camera,
                         mix)
            for j, i in enumerate(indices)]  # fmt: skip


def _manifest_key(frames: int, seed: int, layouts_csv: str | Path | None,
                  camera: Camera = KITTI, mix: str = "kitti") -> dict[str, Any]:  # fmt: skip
    key: dict[str, Any] = {"generator_version": GENERATOR_VERSION, "frames": int(frames),
                           "seed": int(seed), "layouts_csv": None}  # fmt: skip
    if layouts_csv is not None:
        p = Path(layouts_csv)
        key["layouts_csv"] = {"name": p.name, "bytes": p.stat().st_size}
    if not camera.is_kitti:  # KITTI's camera keeps the key of sets made before cameras
        key["camera"] = {"focal": camera.focal, "cx": camera.cx, "cy": camera.cy,
                         "height": camera.height, "width": camera.width}
    if mix != "kitti":  # KITTI's mix keeps the key of sets made before mixes
        spec = object_mix(mix).spec()  # an unknown name fails here, before any comparison
        key["mix"] = mix
        # What the mix draws, not only its name: a set made before a mix's shares changed
        # is not that mix's any more, and is made again.
        key["mix_spec"] = spec
    return key


def read_manifest(out_dir: str | Path) -> dict[str, Any] | None:
    """The manifest of a generated set, or None when absent, unreadable or not ours."""
    try:
        manifest = json.loads((Path(out_dir) / MANIFEST).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    key = manifest.get("key") if isinstance(manifest, dict) else None
    if not isinstance(key, dict) or "generator_version" not in key:
        return None  # a file of that name that this generator did not write
    return manifest


def is_complete(out_dir: str | Path, frames: int, seed: int = 16,
                layouts_csv: str | Path | None = None, camera: Camera = KITTI,
                mix: str = "kitti") -> bool:  # fmt: skip
    """True when out_dir holds a finished set made with these settings (a generation in
    progress, or one interrupted, has a manifest with "complete": false)."""
    manifest = read_manifest(out_dir)
    if manifest is None or manifest.get("key") != _manifest_key(frames, seed, layouts_csv,
                                                                 camera, mix):
        return False
    if manifest.get("complete", True) is not True:  # manifests before v2 were written last
        return False
    out = Path(out_dir)
    last = frame_id(frames - 1) if frames else None
    return last is None or all(
        (out / sub / f"{last}{ext}").is_file()
        for sub, ext in (("image_2", ".png"), ("label_2", ".txt"), ("calib", ".txt"))
    )


_FRAME_DIRS = (("image_2", ".png"), ("label_2", ".txt"), ("calib", ".txt"))
_SPLIT_FILES = ("train.txt", "val.txt", "test.txt")
_MANIFEST_TMP = MANIFEST + ".tmp"


class ForeignFolderError(DatasetError):
    """The output folder holds something the generator did not write: nothing is written.

    folder: the folder; first: the first foreign entry (relative path, "" for the folder).
    """

    def __init__(self, folder: Path, first: str, message: str):
        self.folder = folder
        self.first = first
        super().__init__(message)


def frame_files(frames: int) -> list[str]:
    """Relative paths (posix) of every file a set of `frames` frames consists of, except the
    manifest: image_2/XXXXXX.png, label_2/XXXXXX.txt, calib/XXXXXX.txt and the split files."""
    files = [f"{sub}/{frame_id(i)}{ext}" for sub, ext in _FRAME_DIRS for i in range(frames)]
    return files + list(_SPLIT_FILES)


def owned_files(manifest: dict[str, Any] | None) -> set[str]:
    """The files a manifest says this generator wrote (relative posix paths)."""
    if manifest is None:
        return set()
    files = manifest.get("files")
    if isinstance(files, list) and all(isinstance(f, str) for f in files):
        return set(files)
    frames = manifest["key"].get("frames")  # manifests before the file list: derive it
    return set(frame_files(frames)) if isinstance(frames, int) and frames > 0 else set()


def check_output_folder(out_dir: str | Path) -> set[str]:
    """The files of out_dir that the generator wrote earlier (and may replace or delete).

    Accepts a missing folder, an empty one (empty subfolders are fine) and one holding only
    files listed in its own manifest; anything else raises `ForeignFolderError` naming the
    first foreign file. Reads only: nothing in out_dir is created or changed.
    """
    out = Path(out_dir)
    if not out.exists() and not out.is_symlink():
        return set()
    pick = "pick an empty or new folder"
    if not out.is_dir():
        raise ForeignFolderError(out, "", f"{out} is a file, not a folder: {pick}; "
                                          "nothing was written")  # fmt: skip
    owned = owned_files(read_manifest(out))
    allowed = owned | {MANIFEST, _MANIFEST_TMP} if owned else {_MANIFEST_TMP}
    for top, dirs, files in os.walk(out):
        dirs.sort()
        rel_top = Path(top).relative_to(out)
        # A linked folder or file could lead outside: never write through one.
        entries = [(d, os.path.islink(os.path.join(top, d))) for d in dirs]
        entries += [(f, True) for f in sorted(files)]
        for name, check in entries:
            rel = (rel_top / name).as_posix()
            if check and rel not in allowed:
                raise ForeignFolderError(
                    out, rel,
                    f"{out} holds files the scene generator did not write (first: {rel}); it "
                    f"writes only into an empty folder or one it made itself: {pick}; "
                    "nothing was written",
                )  # fmt: skip
    return owned


def _write_manifest(out: Path, manifest: dict[str, Any]) -> None:
    tmp = out / _MANIFEST_TMP
    tmp.write_text(json.dumps(manifest, indent=1) + "\n", encoding="utf-8")
    os.replace(tmp, out / MANIFEST)  # atomic: a kill leaves the old or the new manifest


def generate(
    out_dir: str | Path,
    frames: int,
    seed: int = 16,
    layouts_csv: str | Path | None = None,
    workers: int = 0,
    overwrite: bool = False,
    log: Callable[[str], None] | None = None,
    camera: Camera = KITTI,
    mix: str = "kitti",
) -> dict[str, Any]:
    """Writes a KITTI-layout set of `frames` synthetic frames into out_dir; returns stats.

    camera: renders through another camera (focal length, principal point, image size; the
    calib files hold its P2); the scenes stay those of `seed` (camera.py).
    mix: the name of the object mix (`layout.MIXES`: "kitti", "quickstart"); ignored for the
    objects of `layouts_csv`.

    Idempotent: when out_dir already holds a complete set with the same settings (see
    `is_complete`) nothing is rendered and the stored stats come back with "cached": True.

    Never overwrites data: out_dir must be missing, empty, or made by this generator
    (`check_output_folder`; else `ForeignFolderError`, before anything is written). A
    manifest with "complete": false that lists every file this run may write (and those of
    the set it replaces) is written first, so an interrupted run stays recognisable as the
    generator's own; then the frames, then files of the earlier set beyond `frames` are
    deleted (only files its manifest lists), the splits (`make_split(ids, seed)`) written,
    and the final manifest (the file list of this set) last.
    workers: processes (0: this one). Frames do not depend on the worker count.
    """
    out = Path(out_dir)
    if frames < 1:
        raise ValueError(f"frames={frames} must be >= 1")
    if not overwrite and is_complete(out, frames, seed, layouts_csv, camera, mix):
        stats = dict(read_manifest(out)["stats"])
        stats["cached"] = True
        return stats
    owned = check_output_folder(out)
    layouts = sources = None
    if layouts_csv is not None:
        groups = load_kitti_layouts(layouts_csv)
        if not groups:
            raise ValueError(f"{layouts_csv}: no usable object rows")
        picked = [groups[i % len(groups)] for i in range(frames)]
        sources = [name for name, _ in picked]
        layouts = [objs for _, objs in picked]
    key = _manifest_key(frames, seed, layouts_csv, camera, mix)
    files = frame_files(frames)
    out.mkdir(parents=True, exist_ok=True)
    _write_manifest(out, {"generator": GENERATOR, "complete": False, "key": key,
                          "files": sorted(owned | set(files))})  # fmt: skip
    for sub, _ in _FRAME_DIRS:
        (out / sub).mkdir(exist_ok=True)
    start = time.perf_counter()
    indices = list(range(frames))
    results: list[dict[str, Any]] = []
    if workers and workers > 1:
        import multiprocessing as mp

        chunk = max(1, min(16, frames // (4 * workers) or 1))
        tasks = [(str(out), seed, indices[i : i + chunk],
                  None if layouts is None else layouts[i : i + chunk], camera, mix)
                 for i in range(0, frames, chunk)]  # fmt: skip
        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
            for res in pool.map(_write_chunk, tasks):
                results += res
                if log:
                    log(f"  {len(results)}/{frames} frames")
    else:
        for i in indices:
            results.append(_write_frame(out, seed, i, None if layouts is None else layouts[i],
                                        camera, mix))
            if log and (i + 1) % 100 == 0:
                log(f"  {i + 1}/{frames} frames")
    seconds = time.perf_counter() - start
    for rel in sorted(owned - set(files) - {MANIFEST, _MANIFEST_TMP}):
        (out / rel).unlink(missing_ok=True)  # a file of the earlier, larger set: ours
    ids = [frame_id(i) for i in indices]
    split = make_split(ids, seed=seed)
    write_split(out, split)
    stats = summarize(results)
    stats.update(frames=frames, seconds=round(seconds, 3),
                 frames_per_second=round(frames / max(seconds, 1e-9), 2), workers=workers,
                 split_sizes={k: len(v) for k, v in split.items()}, cached=False)  # fmt: skip
    manifest = {"generator": GENERATOR, "complete": True, "key": key, "stats": stats,
                "files": files}  # fmt: skip
    if sources is not None:
        manifest["sources"] = sources
    _write_manifest(out, manifest)
    return stats


def summarize(results: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Object counts, class mix and distance percentiles of generated frames."""
    classes: dict[str, int] = {}
    zs: list[float] = []
    for r in results:
        for c in r["classes"]:
            classes[c] = classes.get(c, 0) + 1
        zs += r["z"]
    n = max(1, len(results))
    objects = sum(v for k, v in classes.items() if k != "DontCare")
    dontcare = classes.get("DontCare", 0)
    pct = np.percentile(zs, [5, 50, 95]).round(2).tolist() if zs else [0.0, 0.0, 0.0]
    return {
        "objects": objects,
        "dontcare": dontcare,
        "objects_per_frame": round(objects / n, 3),
        "dontcare_share": round(dontcare / max(1, objects + dontcare), 3),
        "classes": dict(sorted(classes.items(), key=lambda kv: -kv[1])),
        "z_p5_p50_p95": pct,
        "z_max": round(max(zs), 2) if zs else 0.0,
    }
