"""From a DataConfig to the frames of each split: the one place that knows dataset kinds.

- `synthetic`: generated KITTI-format scenes, written once into `cache_dir` (or `root`); the
  generator refuses a folder holding files it did not write (real data is never replaced).
- `kitti`: the official layout under `root`; split files from `split_dir` (or `root`), or
  made with the seed and written to `split_out` when absent.
- `csv`: the PyTorch reference's CSV annotations (`root`) and class list (`csv_classes`).

Images are decoded when a split is read: in collect mode an unreadable image is reported
in the split's ReadSummary and its frame skipped, so a damaged file cannot stop training
in the middle of an epoch. A root, split or class list that cannot be used raises
`DatasetError` (or `DataFormatError`, naming file and line) with what to do, in one line.

`classes_from_data(config)` sets `data.classes` and `model.num_classes` from the data (the
CSV class list, or `data.classes`); call it before building a model.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path

from distinajax import config as config_lib
from distinajax.config import KITTI_CLASSES, Config, ConfigError, DataConfig, ModelConfig
from distinajax.data.records import DatasetError, FrameAnnotation
from distinajax.data.splits import (
    make_split,
    read_split,
    shared_with_train,
    split_path,
    write_split,
)
from distinajax.data.summary import ReadSummary

SPLITS = ("train", "val", "test")
_DEFAULT_NUM_CLASSES = ModelConfig().num_classes  # a config that leaves it unset has this
_KITTI_LAYOUT = "KITTI's training layout (image_2/, label_2/, calib/)"


def ensure_synthetic(data_cfg: DataConfig, seed: int, log: Callable[[str], None] = print,
                     *, replace: bool = True) -> Path:
    """Generates the synthetic set into its cache folder unless a complete one is there.

    The folder must be new, empty or made by the generator; any other raises DatasetError
    before a file is written (e.g. `--set data.root=KITTI` with a synthetic preset).
    replace=False (evaluation): a complete set made with other settings is refused too.
    """
    from distinajax.data import synthetic

    field = "data.root" if data_cfg.root else "data.cache_dir"
    root = Path(data_cfg.root or data_cfg.cache_dir)
    frames, mix = data_cfg.synthetic_frames, data_cfg.synthetic_mix
    if synthetic.is_complete(root, frames=frames, seed=seed, mix=mix):
        return root
    manifest = synthetic.read_manifest(root)
    other = manifest is not None and manifest.get("complete", True) is True
    settings = _set_settings(manifest.get("key", {}), mix) if other else ""
    if not replace and other:
        raise DatasetError(
            f"{field}={root} holds a complete generated set made with other settings "
            f"({settings}) than this run's (generator_version={synthetic.GENERATOR_VERSION}, "
            f"frames={frames}, seed={seed}, mix={mix}); "
            f"evaluation does not replace it. To evaluate on that set, pass --data {root} "
            "(read as KITTI); to evaluate on the run's own scenes, point "
            f"--set {field}=... at a new folder (they are regenerated there); nothing was "
            "written")
    try:
        synthetic.check_output_folder(root)
    except synthetic.ForeignFolderError as e:
        hint = ""
        if (root / "label_2").is_dir():
            hint = f"; to train on the data in {root}, use --data {root} (data.dataset=kitti)"
        what = f"first foreign file: {e.first}" if e.first else "it is not a folder"
        raise DatasetError(
            f"{field}={root} of a synthetic preset holds files the scene generator did not "
            f"write ({what}); generated scenes go only into a new or empty folder, or one "
            f"the generator made: set {field} to one (e.g. --set {field}=cache/synthetic_new)"
            f"{hint}; nothing was written"
        ) from e
    # Two processes where the set is large enough to repay starting them; the frames do not
    # depend on the worker count.
    workers = 2 if frames >= 100 and (os.cpu_count() or 1) >= 2 else 0  # 0: this process
    if other:  # the generator's own files, made again: said, as the run's data changes
        log(f"{root} holds generated scenes made with other settings ({settings}); "
            "they are replaced")
    log(f"generating {frames} synthetic KITTI-format frames ({mix} objects) into {root} "
        f"(seed {seed}, {max(workers, 1)} process{'es' if workers else ''}; done once, then "
        "reused)")
    stats = synthetic.generate(root, frames=frames, seed=seed, mix=mix, workers=workers)
    fps = stats.get("frames_per_second")
    if fps:
        log(f"generated at {fps:.1f} frames/s")
    return root


def _set_settings(key: dict, mix: str) -> str:
    """The settings a generated set's manifest key names, for a message."""
    from distinajax.data import synthetic

    settings = ", ".join(f"{k}={key.get(k, 'kitti' if k == 'mix' else None)}"
                         for k in ("generator_version", "frames", "seed", "mix", "camera",
                                   "layouts_csv")
                         if key.get(k) or k == "mix")  # fmt: skip
    if key.get("mix") == mix and key.get("mix_spec") != synthetic.object_mix(mix).spec():
        settings += f" (the {mix} mix's shares or distances as they were then)"
    return settings


def _has_split(folder: Path | None) -> bool:
    return folder is not None and all(split_path(folder, s).exists() for s in SPLITS)


def _split_ids(all_ids: Sequence[str], split_dir: Path, split_out: Path | None, seed: int,
               log: Callable[[str], None], source: str, *, run_split_first: bool = False,
               write: bool = True) -> tuple[dict[str, list[str]], Path]:
    # A run continued or evaluated keeps the split it trained with (recorded in its folder),
    # whatever split files were written into the data root since.
    order = (split_out, split_dir) if run_split_first else (split_dir, split_out)
    for candidate in order:
        if _has_split(candidate):
            ids = {s: read_split(candidate, s) for s in SPLITS}
            other = split_dir if candidate == split_out else None
            if other is not None and _has_split(other) and any(
                    read_split(other, s) != ids[s] for s in SPLITS):
                log(f"using the run's own split ({candidate}, the one it trained with); the "
                    f"split files in {other} differ from it")
            if write and split_out is not None and candidate != split_out and not any(
                    split_path(split_out, s).exists() for s in SPLITS):
                write_split(split_out, ids)  # recorded: later changes to the root's files
                # cannot change this run's split
            return ids, candidate
    split = make_split(list(all_ids), seed=seed)
    empty = [s for s in SPLITS if not split[s]]
    if empty:  # checked before writing: an empty split file would fail every later run
        raise DatasetError(
            f"{source} has only {len(all_ids)} frames: the 70/10/20 split leaves "
            f"{'/'.join(empty)} empty; add frames, or write train.txt/val.txt/test.txt "
            f"(one frame id a line) and give their folder with --set data.split_dir=DIR"
        )
    if not write:  # evaluating other data: its split, made in memory, written nowhere
        log(f"no split files in {split_dir}: made a 70/10/20 split with seed {seed} "
            f"({len(split['train'])}/{len(split['val'])}/{len(split['test'])}), not written")
        return split, split_dir
    target = split_out or split_dir
    for folder in dict.fromkeys((split_dir, target)):
        present = [s for s in SPLITS if split_path(folder, s).exists()]
        if present:  # a partial set is someone's: neither ignore nor overwrite it
            missing = [f"{s}.txt" for s in SPLITS if s not in present]
            raise DatasetError(
                f"{folder} holds {', '.join(s + '.txt' for s in present)} but not "
                f"{', '.join(missing)}: add the missing split files (one frame id a line), "
                "or move the present ones away to have a 70/10/20 split made")
    write_split(target, split)
    log(f"no split files in {split_dir}: made a 70/10/20 split with seed {seed} "
        f"({len(split['train'])}/{len(split['val'])}/{len(split['test'])}), written to {target}")
    return split, target


def _kitti_root(data_cfg: DataConfig) -> Path:
    """The root of a KITTI-layout dataset, checked: exists, has label_2/ and image_2/."""
    if not data_cfg.root:
        raise ConfigError("data.root is empty: give the KITTI root with "
                          "--set data.root=/path/to/kitti/training")
    root = Path(data_cfg.root).expanduser()
    if not root.exists():
        raise DatasetError(f"data root {root} does not exist: give the folder that holds "
                           f"{_KITTI_LAYOUT} with --data or --set data.root=PATH")
    if not root.is_dir():
        raise DatasetError(f"data root {root} is a file, not a folder: give the folder that "
                           f"holds {_KITTI_LAYOUT} (CSV annotations: give the .csv file "
                           "with --data, or set data.dataset=csv)")
    missing = [d for d in ("label_2", "image_2") if not (root / d).is_dir()]
    if missing:
        raise DatasetError(f"data root {root} has no {' and no '.join(m + '/' for m in missing)}"
                           f" folder: expected {_KITTI_LAYOUT}; point data.root at the folder "
                           "that holds them (for the official set: .../training)")
    return root


def _first_problem(summary: ReadSummary) -> str:
    path, line, field, message = summary.problems[0]
    where = f"{path}:{line}" if line else path
    return f"{where}: field {field!r}: {message}"


def _empty_split(split: str, source: str, listed: int, summary: ReadSummary) -> str:
    """The message for a split that holds no usable frame."""
    text = f"split {split!r} of {source} is empty"
    if listed and summary.problems:
        return (f"{text}: all {listed} of its frames were rejected (first: "
                f"{_first_problem(summary)}); fix or remove them, and list every problem "
                f"with `python -m distinajax.data check {source}`")
    return f"{text}; list its frame ids in the split file, or add frames to the dataset"


def _no_frames(source: str, summary: ReadSummary) -> str:
    if summary.problems:
        return (f"{source} holds no usable frames (first problem: {_first_problem(summary)}); "
                f"list every problem with `python -m distinajax.data check {source} "
                "--csv-classes CLASSES.csv`")
    return f"{source} holds no frames: add img_path,x1,y1,x2,y2,class_name,distance rows"


def load_splits(
    data_cfg: DataConfig,
    *,
    seed: int = 16,
    splits: Sequence[str] = SPLITS,
    split_out: str | Path | None = None,
    on_error: str = "raise",
    log: Callable[[str], None] = print,
    replace_generated: bool = True,
    run_split_first: bool = False,
    write_split_files: bool = True,
) -> tuple[dict[str, list[FrameAnnotation]], dict]:
    """-> ({split: frames}, info) where info records root, split folder and read summary.

    The split: the split files of data.split_dir (default: the root), else those in
    `split_out` (a run's folder), else a 70/10/20 split made with `seed` and written to
    `split_out`; the one used is recorded in `split_out`. run_split_first: `split_out`'s
    first (a resumed or evaluated run keeps its own split). write_split_files=False: nothing
    is written (evaluating other data), and a train split that shares frames with val or
    test is no error (the run did not train on it); else it is one unless
    data.allow_split_overlap (info: split_overlap, split_sizes, split_overlap_allowed).

    replace_generated=False: a synthetic config never regenerates over a complete set made
    with other settings (`ensure_synthetic(replace=False)`); evaluation passes it.

    Every image is decoded once (`verify_images=True`): with on_error="collect" a damaged
    one is counted in the split's summary and its frame skipped; with "raise" it is an error
    naming the file. An empty root or split raises DatasetError.
    """
    from distinajax.data.kitti import list_frame_ids, read_kitti

    names = {"train": data_cfg.train_split, "val": data_cfg.val_split,
             "test": data_cfg.test_split}
    if data_cfg.dataset in ("synthetic", "kitti"):
        if data_cfg.dataset == "synthetic":
            root = ensure_synthetic(data_cfg, seed, log, replace=replace_generated)
        else:
            root = _kitti_root(data_cfg)
        all_ids = list_frame_ids(root)
        if not all_ids:
            raise DatasetError(f"{root / 'label_2'} holds no label files (XXXXXX.txt): "
                               f"expected {_KITTI_LAYOUT}; point data.root at a folder with "
                               "labelled frames")
        split_dir = Path(data_cfg.split_dir) if data_cfg.split_dir else root
        ids, used_dir = _split_ids(all_ids, split_dir, Path(split_out) if split_out else None,
                                   seed, log, str(root), run_split_first=run_split_first,
                                   write=write_split_files)
        overlap = _check_overlap(data_cfg, names, ids, split_dir, used_dir, splits,
                                 own=write_split_files)
        out: dict[str, list[FrameAnnotation]] = {}
        summaries = {}
        for s in splits:
            name = names.get(s, s)
            wanted, _ = _named_split(name, ids, split_dir, used_dir)
            frames, summary = read_kitti(
                root, classes=data_cfg.classes, class_map=data_cfg.class_map,
                distance_target=data_cfg.distance_target, frame_ids=wanted,
                on_error=on_error, verify_images=True,
            )
            if not frames:
                raise DatasetError(_empty_split(name, str(root), len(wanted), summary))
            out[s] = frames
            summaries[s] = summary
        return out, {"root": str(root), "split_dir": str(used_dir), "summaries": summaries,
                     **overlap}
    if data_cfg.dataset == "csv":
        from distinajax.data.csv_format import read_class_list, read_csv_dataset

        _check_csv_files(data_cfg)
        classes = read_class_list(data_cfg.csv_classes)
        if tuple(data_cfg.classes) != classes:
            raise ConfigError(
                f"data.classes={list(data_cfg.classes)} differs from the class list "
                f"{list(classes)} of {data_cfg.csv_classes}: labels would index the wrong "
                "classes; resolve the config with datasets.classes_from_data(config)")
        frames, summary = read_csv_dataset(data_cfg.root, data_cfg.csv_classes,
                                           on_error=on_error, verify_images=True)
        if not frames:
            raise DatasetError(_no_frames(str(data_cfg.root), summary))
        by_id = {f.frame_id: f for f in frames}
        split_dir = Path(data_cfg.split_dir) if data_cfg.split_dir else Path(
            split_out or Path(data_cfg.root).parent)
        ids, used_dir = _split_ids(sorted(by_id), split_dir,
                                   Path(split_out) if split_out else None, seed, log,
                                   str(data_cfg.root), run_split_first=run_split_first,
                                   write=write_split_files)
        overlap = _check_overlap(data_cfg, names, ids, split_dir, used_dir, splits,
                                 own=write_split_files)
        out = {}
        for s in splits:
            name = names.get(s, s)
            wanted, _ = _named_split(name, ids, split_dir, used_dir)
            chosen = [by_id[i] for i in wanted if i in by_id]
            if not chosen:
                raise DatasetError(
                    f"split {name!r} of {data_cfg.root} is empty: none of its "
                    f"{len(wanted)} ids (from {split_path(used_dir, name)}) is a usable image "
                    "path of the CSV; list img_path values as written in the CSV")
            out[s] = chosen
        return out, {"root": str(data_cfg.root), "split_dir": str(used_dir),
                     "summaries": {"all": summary}, **overlap}
    raise ConfigError(f"unknown dataset {data_cfg.dataset!r}")


def _named_split(name: str, ids: dict[str, list[str]], split_dir: Path,
                 used_dir: Path) -> tuple[list[str], Path]:
    """The ids of split file `name` and its path: one of the set in use, else a file of
    split_dir (or of the folder in use)."""
    if name in ids:
        return ids[name], split_path(used_dir, name)
    folder = split_dir if split_path(split_dir, name).exists() else used_dir
    return _read_named_split(folder, name), split_path(folder, name)


def _check_overlap(data_cfg: DataConfig, names: dict[str, str], ids: dict[str, list[str]],
                   split_dir: Path, used_dir: Path, wanted: Sequence[str], *,
                   own: bool = True) -> dict:
    """Refuses a train split that shares frames with val or test (a score on trained frames
    would pass for one on new frames) unless data.allow_split_overlap; checked whichever
    splits are read, so training and the test evaluation both stop. -> the info entries
    split_overlap ({"train&val": n, ...}, shared only), split_sizes, split_overlap_allowed.
    own=False (evaluating other data than the run's): that data's train split is not what
    the run trained on, so it is neither checked nor reported."""
    listed: dict[str, tuple[list[str], Path]] = {}
    for role in SPLITS:
        name = names[role]
        present = name in ids or any(split_path(d, name).exists() for d in (split_dir, used_dir))
        if present or role in wanted:  # a named split file that is absent and unused: skip
            listed[role] = _named_split(name, ids, split_dir, used_dir)
    shared = shared_with_train({r: v[0] for r, v in listed.items()}) \
        if "train" in listed and own else {}
    if shared and not data_cfg.allow_split_overlap:
        parts = [f"{listed[r][1]}{'' if listed[r][1].stem == r else f' ({r})'} shares "
                 f"{len(v)} frame{'s' if len(v) > 1 else ''} with it (first: "
                 f"{', '.join(v[:3])})" for r, v in shared.items()]
        raise DatasetError(
            f"the train split {listed['train'][1]} lists frames of other splits: "
            f"{'; '.join(parts)}. A score on trained frames says nothing about new ones: "
            "remove them from one of the files, or pass --set data.allow_split_overlap=true to "
            "train and evaluate on the same frames on purpose")
    return {"split_overlap": {f"train&{r}": len(v) for r, v in shared.items()},
            "split_sizes": {r: len(v[0]) for r, v in listed.items()},
            "split_overlap_allowed": bool(data_cfg.allow_split_overlap)}


def _read_named_split(directory: Path, name: str) -> list[str]:
    """A split file other than train/val/test (e.g. data.test_split=night), as a clear error
    when it is missing."""
    try:
        return read_split(directory, name)
    except FileNotFoundError as e:
        raise DatasetError(str(e)) from e


def _check_csv_files(data_cfg: DataConfig) -> None:
    if not data_cfg.root or not data_cfg.csv_classes:
        raise ConfigError("the csv dataset needs data.root=<annotations.csv> and "
                          "data.csv_classes=<classes.csv>")
    files = (("data.root", data_cfg.root, "annotations (img_path,x1,y1,x2,y2,class_name,"
              "distance rows)"), ("data.csv_classes", data_cfg.csv_classes,
                                  "class list (class_name,id rows)"))  # fmt: skip
    for field, value, what in files:
        path = Path(value).expanduser()
        if not path.is_file():
            state = "is a folder" if path.is_dir() else "does not exist"
            raise DatasetError(f"{field}={path} {state}: give the CSV dataset's {what} file")


def classes_from_data(config: Config, *, num_classes_given: bool | None = None) -> Config:
    """`config` with `data.classes` and `model.num_classes` taken from the data.

    dataset=csv with data.csv_classes: the class list file decides, with the reference's
    meaning of ids: max(id) + 1 classes, label = id, an id without a name gets the name
    `class_<id>` (`csv_format.read_class_list`). data.classes must be the default (KITTI's,
    i.e. unset) or equal that list, else ConfigError. Other datasets (and csv without a
    class list): model.num_classes = len(data.classes).
    num_classes_given: whether model.num_classes was set on purpose (train.py: a `--set
    model.num_classes=...`); None: a value other than ModelConfig's default counts as set.
    A count set on purpose must equal the number of classes, else ConfigError.
    Raises DataFormatError (file:line) for a malformed class list, DatasetError when the
    file is missing.
    """
    data = config.data
    classes = tuple(data.classes)
    source = f"data.classes has {len(classes)} names {list(classes)}"
    if data.dataset == "csv" and data.csv_classes:
        from distinajax.data.csv_format import read_class_list

        path = Path(data.csv_classes).expanduser()
        if not path.is_file():
            raise DatasetError(f"data.csv_classes={path} does not exist: give the class list "
                               "file of the CSV dataset (class_name,id rows)")
        listed = read_class_list(path)
        if classes not in (KITTI_CLASSES, listed):
            raise ConfigError(
                f"data.classes={list(classes)} disagrees with the class list {list(listed)} "
                f"of {path}: for a CSV dataset the class list file defines the classes; leave "
                "data.classes unset (or fix the file)")
        classes = listed
        source = f"the class list {path} has {len(classes)} classes {list(classes)}"
    n = config.model.num_classes
    if num_classes_given is None:
        num_classes_given = n != _DEFAULT_NUM_CLASSES
    if num_classes_given and n != len(classes):
        # the model's class outputs and the labels would disagree; never a silent choice
        raise ConfigError(
            f"model.num_classes={n} but {source}: leave model.num_classes unset (it follows "
            f"the classes) or set it to {len(classes)}")
    return config_lib.replace(config, data={"classes": classes},
                              model={"num_classes": len(classes)})
