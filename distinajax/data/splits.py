"""Deterministic train/val/test splits of frame ids, and the split files that hold them.

A split file is one frame id a line (`train.txt`, `val.txt`, `test.txt`). Files written by
hand are accepted too: blank lines, surrounding spaces, CRLF endings and `#` comments are
fine; duplicates and ids with inner spaces are errors (file:line). Each file is written
atomically: a kill or a full disk leaves the complete old file or the complete new one.
The train split shares no frame with val or test unless data.allow_split_overlap says so
(`shared_with_train`, `overlap_note`).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np

from distinajax.data.records import DataFormatError
from distinajax.files import atomic_write_text

SPLIT_NAMES = ("train", "val", "test")


def make_split(
    frame_ids: Iterable[str],
    seed: int = 16,
    fractions: Sequence[float] = (0.7, 0.1, 0.2),
) -> dict[str, list[str]]:
    """Splits ids into {"train", "val", "test"}, each list sorted.

    The sorted ids are permuted by `np.random.default_rng(seed).permutation`; val and test
    get floor(n * fraction) ids (in that order after train), train gets the remainder.
    7481 KITTI frames -> 5237 / 748 / 1496.
    """
    ids = sorted(str(i) for i in frame_ids)
    if len(set(ids)) != len(ids):
        dupes = sorted(i for i, c in Counter(ids).items() if c > 1)[:5]
        raise ValueError(f"frame ids contain duplicates, e.g. {dupes}")
    fractions = tuple(float(f) for f in fractions)
    if len(fractions) != 3 or not all(math.isfinite(f) and f >= 0 for f in fractions) \
            or abs(sum(fractions) - 1) > 1e-6:  # nan passes every comparison: test finite
        raise ValueError(f"fractions={fractions}: need 3 finite values >= 0 that sum to 1")
    n = len(ids)
    # The epsilon keeps e.g. 100 * 0.29 = 28.999999999999996 from flooring to 28.
    n_val = math.floor(n * fractions[1] + 1e-9)
    n_test = math.floor(n * fractions[2] + 1e-9)
    n_train = n - n_val - n_test
    order = np.random.default_rng(seed).permutation(n)
    shuffled = [ids[i] for i in order]
    return {
        "train": sorted(shuffled[:n_train]),
        "val": sorted(shuffled[n_train : n_train + n_val]),
        "test": sorted(shuffled[n_train + n_val :]),
    }


def write_split(directory: str | Path, split: Mapping[str, Sequence[str]]) -> list[Path]:
    """Writes `<directory>/<name>.txt` for each entry, one id a line; returns the paths."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, ids in split.items():
        paths.append(atomic_write_text(directory / f"{name}.txt", "".join(f"{i}\n" for i in ids)))
    return paths


def shared_with_train(split: Mapping[str, Sequence[str]]) -> dict[str, list[str]]:
    """{"val": ids, "test": ids}: the ids each other split shares with split["train"], in
    that split's order; splits that share none are left out."""
    train = set(split.get("train", ()))
    shared = {name: [i for i in ids if i in train] for name, ids in split.items()
              if name != "train"}
    return {name: ids for name, ids in shared.items() if ids}


def overlap_note(info: Mapping) -> str | None:
    """The sentence that results state when the train split shares frames with val/test
    (allowed by data.allow_split_overlap; `datasets.load_splits`' info), else None."""
    overlap = info.get("split_overlap") or {}
    if not overlap:
        return None
    sizes = info.get("split_sizes") or {}
    parts = []
    for key, n in overlap.items():
        name = key.split("&", 1)[1]
        total = f" of the {sizes[name]}" if name in sizes else ""
        parts.append(f"{n}{total} {name} frames")
    return (f"note: the train split also holds {' and '.join(parts)} "
            "(data.allow_split_overlap=true): scores on those splits include frames the "
            "model trained on and say nothing about new frames")


def split_path(directory: str | Path, name: str) -> Path:
    """`<directory>/<name>.txt`; a name that already ends in .txt or holds a path is a file."""
    if name.endswith(".txt") or "/" in name:
        path = Path(name)
        return path if path.is_absolute() else Path(directory) / path
    return Path(directory) / f"{name}.txt"


def read_split(directory: str | Path, name: str) -> list[str]:
    """The ids in a split file, in file order. Missing or empty file: a clear error."""
    path = split_path(directory, name)
    if not path.is_file():
        present = sorted(p.name for p in Path(directory).glob("*.txt"))
        raise FileNotFoundError(
            f"split file {path} not found (present in {directory}: {present or 'none'}); "
            "write one with `python -m distinajax.data split ROOT --out DIR`"
        )
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise DataFormatError(str(path), 0, "id", f"not UTF-8 text: {e}") from e
    ids: list[str] = []
    first_seen: dict[str, int] = {}
    for line, raw in enumerate(text.split("\n"), start=1):
        entry = raw.split("#", 1)[0].strip()
        if not entry:
            continue
        if len(entry.split()) != 1:
            raise DataFormatError(str(path), line, "id", f"{entry!r} is not a single frame id")
        if entry in first_seen:
            raise DataFormatError(
                str(path), line, "id", f"{entry!r} already listed on line {first_seen[entry]}"
            )
        first_seen[entry] = line
        ids.append(entry)
    if not ids:
        raise DataFormatError(str(path), 0, "id", "split file lists no frame ids: list one "
                              "frame id a line, or write the splits with `python -m "
                              "distinajax.data split ROOT`")
    return ids
