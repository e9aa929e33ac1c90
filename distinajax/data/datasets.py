"""From a DataConfig to the frames of each split: the one place that knows dataset kinds.

- `synthetic`: generated KITTI-format scenes, written once into `cache_dir` (or `root`).
- `kitti`: the official layout under `root`; split files from `split_dir` (or `root`), or
  made with the seed and written to `split_out` when absent.
- `csv`: the PyTorch reference's CSV annotations (`root`) and class list (`csv_classes`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

from distinajax.config import ConfigError, DataConfig
from distinajax.data.records import FrameAnnotation
from distinajax.data.splits import make_split, read_split, split_path, write_split

SPLITS = ("train", "val", "test")


class DatasetError(RuntimeError):
    """A dataset root or split that cannot be used; the message says what to change."""


def ensure_synthetic(data_cfg: DataConfig, seed: int, log: Callable[[str], None] = print) -> Path:
    """Generates the synthetic set into its cache folder unless a complete one is there."""
    from distinajax.data import synthetic

    root = Path(data_cfg.root or data_cfg.cache_dir)
    if synthetic.is_complete(root, frames=data_cfg.synthetic_frames, seed=seed):
        return root
    log(f"generating {data_cfg.synthetic_frames} synthetic KITTI-format frames into {root} "
        f"(seed {seed}; done once, then reused)")
    stats = synthetic.generate(root, frames=data_cfg.synthetic_frames, seed=seed)
    fps = stats.get("frames_per_second")
    if fps:
        log(f"generated at {fps:.1f} frames/s")
    return root


def _split_ids(all_ids: Sequence[str], split_dir: Path, split_out: Path | None, seed: int,
               log: Callable[[str], None]) -> tuple[dict[str, list[str]], Path]:
    for candidate in (split_dir, split_out):
        if candidate is not None and all(split_path(candidate, s).exists() for s in SPLITS):
            return {s: read_split(candidate, s) for s in SPLITS}, candidate
    split = make_split(list(all_ids), seed=seed)
    target = split_out or split_dir
    write_split(target, split)
    log(f"no split files in {split_dir}: made a 70/10/20 split with seed {seed} "
        f"({len(split['train'])}/{len(split['val'])}/{len(split['test'])}), written to {target}")
    return split, target


def load_splits(
    data_cfg: DataConfig,
    *,
    seed: int = 16,
    splits: Sequence[str] = SPLITS,
    split_out: str | Path | None = None,
    on_error: str = "raise",
    log: Callable[[str], None] = print,
) -> tuple[dict[str, list[FrameAnnotation]], dict]:
    """-> ({split: frames}, info) where info records root, split folder and read summary."""
    from distinajax.data.kitti import list_frame_ids, read_kitti

    names = {"train": data_cfg.train_split, "val": data_cfg.val_split,
             "test": data_cfg.test_split}
    if data_cfg.dataset in ("synthetic", "kitti"):
        if data_cfg.dataset == "synthetic":
            root = ensure_synthetic(data_cfg, seed, log)
        else:
            if not data_cfg.root:
                raise ConfigError("data.root is empty: give the KITTI root with "
                                  "--set data.root=/path/to/kitti/training")
            root = Path(data_cfg.root)
            if not (root / "label_2").is_dir() or not (root / "image_2").is_dir():
                raise DatasetError(f"KITTI root {root} has no label_2/ and image_2/ folders "
                                   "(expected the official training layout)")
        split_dir = Path(data_cfg.split_dir) if data_cfg.split_dir else root
        ids, used_dir = _split_ids(list_frame_ids(root), split_dir,
                                   Path(split_out) if split_out else None, seed, log)
        out: dict[str, list[FrameAnnotation]] = {}
        summaries = {}
        for s in splits:
            name = names.get(s, s)
            wanted = ids[name] if name in ids else read_split(used_dir, name)
            frames, summary = read_kitti(
                root, classes=data_cfg.classes, class_map=data_cfg.class_map,
                distance_target=data_cfg.distance_target, frame_ids=wanted,
                on_error=on_error,
            )
            if not frames:
                raise DatasetError(f"split {name!r} of {root} is empty")
            out[s] = frames
            summaries[s] = summary
        return out, {"root": str(root), "split_dir": str(used_dir), "summaries": summaries}
    if data_cfg.dataset == "csv":
        from distinajax.data.csv_format import read_csv_dataset

        if not data_cfg.root or not data_cfg.csv_classes:
            raise ConfigError("the csv dataset needs data.root=<annotations.csv> and "
                              "data.csv_classes=<classes.csv>")
        frames, summary = read_csv_dataset(data_cfg.root, data_cfg.csv_classes,
                                           on_error=on_error)
        if not frames:
            raise DatasetError(f"{data_cfg.root} holds no frames")
        by_id = {f.frame_id: f for f in frames}
        split_dir = Path(data_cfg.split_dir) if data_cfg.split_dir else Path(
            split_out or Path(data_cfg.root).parent)
        ids, used_dir = _split_ids(sorted(by_id), split_dir,
                                   Path(split_out) if split_out else None, seed, log)
        out = {}
        for s in splits:
            chosen = [by_id[i] for i in ids[names.get(s, s)] if i in by_id]
            if not chosen:
                raise DatasetError(f"split {s!r} of {data_cfg.root} is empty")
            out[s] = chosen
        return out, {"root": str(data_cfg.root), "split_dir": str(used_dir),
                     "summaries": {"all": summary}}
    raise ConfigError(f"unknown dataset {data_cfg.dataset!r}")
