"""Image files: their size from the header, a full decode that catches truncated files, and
a thread pool that checks many at once. Shared by the KITTI and CSV readers."""

from __future__ import annotations

import errno
import os
import struct
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from distinajax.data.records import DataFormatError

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_JPEG_SOI, _JPEG_SOS, _JPEG_EOI = b"\xff\xd8", b"\xff\xda", b"\xff\xd9"
_DAMAGED = "replace the file, or leave its frame out of the split"


def _png_header_size(path: Path, head: bytes) -> tuple[int, int]:
    if len(head) < 24 or head[12:16] != b"IHDR":
        raise DataFormatError(str(path), 0, "image", "PNG without an IHDR header")
    width, height = struct.unpack(">II", head[16:24])
    if width == 0 or height == 0:
        raise DataFormatError(str(path), 0, "image", f"PNG header says {width}x{height}")
    return int(height), int(width)


def link_problem(path: str | Path) -> str | None:
    """Why the symlink `path` leads to no file (a loop, a missing target); None when `path`
    is no symlink or its target exists."""
    path = Path(path)
    if not path.is_symlink():
        return None
    try:
        path.stat()
    except OSError as e:
        if e.errno == errno.ELOOP:
            return ("is a symlink loop (its links lead back to themselves): replace it with "
                    "the image file or a link to one")
        try:
            target = os.readlink(path)
        except OSError:
            target = "?"
        return (f"is a broken symlink (to {target}, which does not exist): link it to the "
                "image file, or leave its frame out")
    return None


def _unreadable(path: Path, e: OSError) -> DataFormatError:
    problem = link_problem(path)
    return DataFormatError(str(path), 0, "image", problem or f"cannot read image: {e}")


def _read_head(path: Path) -> bytes:
    try:
        with path.open("rb") as f:
            return f.read(24)
    except OSError as e:
        raise _unreadable(path, e) from e


def read_image_size(path: str | Path) -> tuple[int, int]:
    """(height, width) of an image: from the PNG IHDR header, else by decoding with cv2."""
    path = Path(path)
    head = _read_head(path)
    if head.startswith(_PNG_SIGNATURE):
        return _png_header_size(path, head)
    image = decode_image(path)
    return int(image.shape[0]), int(image.shape[1])


def decode_image(path: str | Path) -> np.ndarray:
    """Fully decodes an image with cv2: [H, W, C] or [H, W] uint8; DataFormatError if it fails.

    A truncated or damaged PNG fails in libpng (CRC or missing data); a JPEG must also end
    with its end-of-image marker, since some libjpeg builds fill a cut-off JPEG with grey.
    """
    import cv2  # lazy: cv2 is slow to import and most reads never decode

    path = Path(path)
    try:
        raw = path.read_bytes()  # not cv2.imread: it mishandles non-ASCII paths
    except OSError as e:
        raise _unreadable(path, e) from e
    if raw.startswith(_JPEG_SOI) and raw.rfind(_JPEG_EOI) < raw.rfind(_JPEG_SOS):
        # In entropy-coded data 0xFF is always followed by 0x00 or a restart marker, so no
        # end-of-image marker after the last start-of-scan means the file was cut.
        raise DataFormatError(str(path), 0, "image",
                              f"JPEG data ends before its end-of-image marker (truncated "
                              f"file): {_DAMAGED}")  # fmt: skip
    data = np.frombuffer(raw, np.uint8)
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if image is None or image.ndim < 2 or 0 in image.shape[:2]:
        raise DataFormatError(str(path), 0, "image",
                              f"image cannot be decoded (empty, truncated or damaged file): "
                              f"{_DAMAGED}")  # fmt: skip
    return image


def verify_image(path: str | Path, image_size: tuple[int, int]) -> None:
    """Decodes the image and checks that its size matches `image_size` (h, w) from the header."""
    image = decode_image(path)
    if tuple(image.shape[:2]) != tuple(image_size):
        raise DataFormatError(
            str(path), 0, "image",
            f"decoded size {image.shape[1]}x{image.shape[0]} differs from header "
            f"{image_size[1]}x{image_size[0]}: {_DAMAGED}",
        )  # fmt: skip


def checked_image_size(path: str | Path, verify: bool = True) -> tuple[int, int]:
    """(height, width) of an image; with `verify` the whole image is decoded once (a PNG's
    header size must match the decoded one), so a truncated file is caught here."""
    path = Path(path)
    head = _read_head(path)
    if not head.startswith(_PNG_SIGNATURE):
        image = decode_image(path)  # the size needs a decode anyway: that is the check
        return int(image.shape[0]), int(image.shape[1])
    size = _png_header_size(path, head)
    if verify:
        verify_image(path, size)
    return size


def _io_threads() -> int:
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    return max(1, min(8, cores))


def map_images(
    fn: Callable[[Path], tuple[int, int]], paths: Sequence[Path]
) -> Iterator[tuple[int, int] | DataFormatError]:
    """fn over paths on a thread pool (cv2 and file reads release the GIL), in order; a
    DataFormatError is yielded in place of its result, so the caller decides per frame."""

    def safe(path: Path) -> tuple[int, int] | DataFormatError:
        try:
            return fn(path)
        except DataFormatError as e:
            return e

    threads = _io_threads()
    if threads == 1 or len(paths) < 2:
        yield from map(safe, paths)
        return
    pool = ThreadPoolExecutor(threads, thread_name_prefix="decode")
    try:
        futures = [pool.submit(safe, path) for path in paths]
        for future in futures:
            yield future.result()
    finally:  # closed early (a strict read that raised): drop the decodes not started
        pool.shutdown(wait=False, cancel_futures=True)
