"""The dataset factory: clear errors for unusable roots and splits, damaged images skipped,
real data never overwritten by the generator, splits reused, classes from the data."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from distinajax import config as config_lib
from distinajax.config import KITTI_CLASSES, ConfigError, DataConfig
from distinajax.data.datasets import (
    DatasetError,
    classes_from_data,
    ensure_synthetic,
    load_splits,
)
from distinajax.data.records import DataFormatError


def test_missing_kitti_root_is_a_clear_error(tmp_path):
    with pytest.raises(ConfigError, match="data.root is empty"):
        load_splits(DataConfig(dataset="kitti", root=""))
    with pytest.raises(DatasetError, match=r"nowhere does not exist: give the folder"):
        load_splits(DataConfig(dataset="kitti", root=str(tmp_path / "nowhere")))


def test_empty_split_is_a_clear_error(tiny_synthetic_root, tmp_path):
    splits = tmp_path / "splits"
    splits.mkdir()
    for name, ids in (("train", "000000\n"), ("val", "000001\n"), ("test", "")):
        (splits / f"{name}.txt").write_text(ids)
    cfg = DataConfig(dataset="kitti", root=str(tiny_synthetic_root), split_dir=str(splits))
    with pytest.raises(DataFormatError, match=r"test\.txt.*lists no frame ids"):
        load_splits(cfg, splits=("train",), log=lambda s: None)


def test_split_is_made_once_and_reused(tiny_synthetic_root, tmp_path):
    import shutil

    root = tmp_path / "kitti"
    shutil.copytree(tiny_synthetic_root, root)
    for name in ("train", "val", "test"):
        (root / f"{name}.txt").unlink()
    cfg = config_lib.replace(config_lib.Config(), data={"dataset": "kitti", "root": str(root)})
    messages: list[str] = []
    first, info = load_splits(cfg.data, split_out=tmp_path / "run", log=messages.append)
    assert "made a 70/10/20 split with seed 16" in messages[0]
    again, info2 = load_splits(cfg.data, split_out=tmp_path / "run", log=messages.append)
    assert len(messages) == 1 and info2["split_dir"] == str(tmp_path / "run")
    assert [f.frame_id for f in again["test"]] == [f.frame_id for f in first["test"]]
    ids = {s: {f.frame_id for f in first[s]} for s in first}
    assert not (ids["train"] & ids["val"]) and not (ids["train"] & ids["test"])
    assert sum(len(v) for v in ids.values()) == 24


# ---------------------------------------------------------------------------------------------
# Clear errors for roots that cannot be used


CAR = "Car 0.00 0 -0.20 10 5 50 30 1.50 1.60 3.90 1.0 1.5 20.0 0.01\n"


def small_kitti(root: Path, frames: int, size: tuple[int, int] = (40, 100)) -> Path:
    """A KITTI-layout folder of `frames` noise PNGs with one Car each (no split files)."""
    for sub in ("image_2", "label_2"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for i in range(frames):
        (root / "label_2" / f"{i:06d}.txt").write_text(CAR)
        image = rng.integers(0, 255, (*size, 3), dtype=np.uint8)
        assert cv2.imwrite(str(root / "image_2" / f"{i:06d}.png"), image)
    return root


def truncate(path: Path) -> None:
    """Cuts a PNG after its header and part of its pixel data: the header still reads."""
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def test_unusable_kitti_roots_name_the_path_and_what_to_do(tmp_path):
    kitti = tmp_path / "kitti"
    (kitti / "image_2").mkdir(parents=True)
    with pytest.raises(DatasetError, match=r"kitti has no label_2/ folder.*training layout"):
        load_splits(DataConfig(dataset="kitti", root=str(kitti)), log=lambda s: None)
    (kitti / "label_2").mkdir()
    with pytest.raises(DatasetError, match=r"label_2 holds no label files"):
        load_splits(DataConfig(dataset="kitti", root=str(kitti)), log=lambda s: None)
    assert sorted(p.name for p in kitti.iterdir()) == ["image_2", "label_2"]  # no split files
    (tmp_path / "file").write_text("x")
    with pytest.raises(DatasetError, match="is a file, not a folder"):
        load_splits(DataConfig(dataset="kitti", root=str(tmp_path / "file")))


def test_too_few_frames_for_a_split_is_an_error_before_any_split_file(tmp_path):
    root = small_kitti(tmp_path / "kitti", 4)
    with pytest.raises(DatasetError, match=r"only 4 frames.*leaves val/test empty.*split_dir"):
        load_splits(DataConfig(dataset="kitti", root=str(root)), log=lambda s: None)
    assert not list(root.glob("*.txt"))


def test_truncated_image_is_skipped_and_counted_in_any_split(tmp_path):
    root = small_kitti(tmp_path / "kitti", 12)
    split = {"train": [0, 1, 2, 3, 4, 5, 6, 7], "val": [8, 9], "test": [10, 11]}
    for name, ids in split.items():
        (root / f"{name}.txt").write_text("".join(f"{i:06d}\n" for i in ids))
    bad = [root / "image_2" / f"{i:06d}.png" for i in (3, 9, 11)]  # one in each split
    for path in bad:
        truncate(path)
    cfg = DataConfig(dataset="kitti", root=str(root))
    frames, info = load_splits(cfg, on_error="collect")
    for name, path in zip(("train", "val", "test"), bad, strict=True):
        summary = info["summaries"][name]
        assert summary.rejected_frames == 1 and not summary.ok
        assert [p[0] for p in summary.problems] == [str(path)]
        assert "truncated" in summary.problems[0][3]
        assert path.stem not in {f.frame_id for f in frames[name]}
        assert len(frames[name]) == len(split[name]) - 1
    with pytest.raises(DataFormatError) as raised:  # strict mode: the file is named
        load_splits(cfg, on_error="raise")
    assert raised.value.path == str(bad[0]) and raised.value.field == "image"
    # A split whose every frame is damaged: one line naming the split and the first file.
    truncate(root / "image_2" / "000008.png")
    with pytest.raises(DatasetError, match=r"split 'val' .* all 2 of its frames were rejected "
                                           r"\(first: .*000008\.png"):
        load_splits(cfg, on_error="collect")


@pytest.mark.real_data
def test_truncated_real_png_is_skipped(shared_data, tmp_path):
    sample = shared_data / "kitti_sample"
    root = tmp_path / "kitti"
    ids = sorted(p.stem for p in (sample / "label_2").glob("*.txt"))[:3]
    for sub, ext in (("image_2", ".png"), ("label_2", ".txt"), ("calib", ".txt")):
        (root / sub).mkdir(parents=True)
        for i in ids:
            shutil.copyfile(sample / sub / f"{i}{ext}", root / sub / f"{i}{ext}")
    path = root / "image_2" / f"{ids[1]}.png"
    path.write_bytes(path.read_bytes()[:-4096])  # the last 4 KB of pixel data missing
    from distinajax.data.images import read_image_size
    from distinajax.data.kitti import read_kitti

    assert read_image_size(path) == (375, 1242)  # the header alone looks fine
    frames, summary = read_kitti(root, on_error="collect")
    assert [f.frame_id for f in frames] == [ids[0], ids[2]]
    assert summary.rejected_frames == 1 and summary.problems[0][0] == str(path)


def test_synthetic_preset_refuses_real_data_as_its_folder(tmp_path):
    kitti = small_kitti(tmp_path / "kitti", 3)
    (kitti / "train.txt").write_text("000000\n")
    before = {p.relative_to(kitti): p.read_bytes() for p in kitti.rglob("*") if p.is_file()}
    for field in ("root", "cache_dir"):
        cfg = DataConfig(dataset="synthetic", synthetic_frames=3, **{field: str(kitti)})
        with pytest.raises(DatasetError) as info:
            load_splits(cfg, log=lambda s: None)
        message = str(info.value)
        assert f"data.{field}={kitti}" in message and "nothing was written" in message
        assert "--data" in message  # it looks like KITTI: says how to train on it
        with pytest.raises(DatasetError):
            ensure_synthetic(cfg, seed=16, log=lambda s: None)
    after = {p.relative_to(kitti): p.read_bytes() for p in kitti.rglob("*") if p.is_file()}
    assert after == before


def test_synthetic_preset_regenerates_its_own_folder(tmp_path):
    cache = tmp_path / "cache"
    messages: list[str] = []
    cfg = DataConfig(dataset="synthetic", cache_dir=str(cache), synthetic_frames=10)
    ensure_synthetic(cfg, seed=16, log=messages.append)
    cfg = DataConfig(dataset="synthetic", cache_dir=str(cache), synthetic_frames=11)
    frames, _ = load_splits(cfg, log=messages.append)  # other size: regenerated in place
    assert sum(len(v) for v in frames.values()) == 11 and len(messages) == 5
    assert "frames=10" in messages[2] and "they are replaced" in messages[2]  # said why


# ---------------------------------------------------------------------------------------------
# Classes from the data


def csv_dataset(tmp_path: Path, classes: str, rows: list[str]) -> tuple[Path, Path]:
    assert cv2.imwrite(str(tmp_path / "a.png"), np.zeros((40, 100, 3), np.uint8))
    (tmp_path / "ann.csv").write_text("".join(f"{r}\n" for r in rows))
    (tmp_path / "classes.csv").write_text(classes)
    return tmp_path / "ann.csv", tmp_path / "classes.csv"


def test_classes_from_csv_keep_the_reference_ids(tmp_path):
    ann, cls = csv_dataset(tmp_path, "Car,0\nCyclist,4\nPedestrian,2\n",
                           [f"a.png,1,1,{5 + i},5,{c},4" for i, c in
                            enumerate(["Car", "Pedestrian", "Cyclist"] * 4)])  # fmt: skip
    cfg = config_lib.replace(config_lib.Config(), data={
        "dataset": "csv", "root": str(ann), "csv_classes": str(cls)})
    with pytest.raises(ConfigError, match="differs from the class list"):  # unresolved
        load_splits(cfg.data, log=lambda s: None)
    resolved = classes_from_data(cfg)
    assert resolved.data.classes == ("Car", "class_1", "Pedestrian", "class_3", "Cyclist")
    assert resolved.model.num_classes == 5  # max(id) + 1, as the reference
    config_lib.validate_for_training(resolved)
    assert classes_from_data(resolved) == resolved
    (tmp_path / "ann.csv").write_text("a.png,1,1,5,5,Car,4\na.png,1,1,5,5,Cyclist,4\n")
    (tmp_path / "split").mkdir()
    for name in ("train", "val", "test"):
        (tmp_path / "split" / f"{name}.txt").write_text("a.png\n")
    data = config_lib.replace(resolved, data={"split_dir": str(tmp_path / "split"),
                                              "allow_split_overlap": True}).data
    frames, _ = load_splits(data, log=lambda s: None)
    assert frames["train"][0].labels.tolist() == [0, 4]  # label = id
    # A class list that disagrees with an explicit data.classes is an error, not a guess.
    other = config_lib.replace(cfg, data={"classes": ("Car", "Truck")})
    with pytest.raises(ConfigError, match="disagrees with the class list"):
        classes_from_data(other)


def test_classes_from_data_for_kitti_follow_data_classes():
    cfg = config_lib.replace(config_lib.Config(), data={"classes": ("Car", "Pedestrian")})
    assert cfg.model.num_classes == 8
    resolved = classes_from_data(cfg)
    assert resolved.model.num_classes == 2 and resolved.data.classes == ("Car", "Pedestrian")
    assert classes_from_data(config_lib.Config()).model.num_classes == len(KITTI_CLASSES)


def test_bad_class_list_names_file_and_line(tmp_path):
    ann, cls = csv_dataset(tmp_path, "Car,0\nPedestrian,one\n", ["a.png,1,1,5,5,Car,4"])
    cfg = config_lib.replace(config_lib.Config(), data={
        "dataset": "csv", "root": str(ann), "csv_classes": str(cls)})
    with pytest.raises(DataFormatError) as info:
        classes_from_data(cfg)
    assert (info.value.path, info.value.line, info.value.field) == (str(cls), 2, "id")
    missing = config_lib.replace(cfg, data={"csv_classes": str(tmp_path / "nope.csv")})
    with pytest.raises(DatasetError, match="nope.csv does not exist"):
        classes_from_data(missing)
    with pytest.raises(DatasetError, match="nope.csv does not exist"):
        load_splits(missing.data)


def test_bad_class_map_is_a_config_error(tmp_path):
    root = small_kitti(tmp_path / "kitti", 10)
    cfg = DataConfig(dataset="kitti", root=str(root), class_map=(("Van", "Lorry"),))
    with pytest.raises(ConfigError, match=r"class_map target 'Lorry' \(for 'Van'\) is not a "
                                          r"class; choose one of"):
        load_splits(cfg, log=lambda s: None)


def test_a_partial_set_of_split_files_is_never_overwritten(tmp_path):
    root = small_kitti(tmp_path / "kitti", 10)
    (root / "train.txt").write_text("000001\n")
    with pytest.raises(DatasetError, match=r"holds train\.txt but not val\.txt, test\.txt"):
        load_splits(DataConfig(dataset="kitti", root=str(root)), log=lambda s: None)
    assert (root / "train.txt").read_text() == "000001\n"
    assert not (root / "val.txt").exists()
    with pytest.raises(DatasetError, match="holds train.txt"):  # nor silently ignored
        load_splits(DataConfig(dataset="kitti", root=str(root)), split_out=tmp_path / "run",
                    log=lambda s: None)
    assert not (tmp_path / "run").exists()


def test_a_run_keeps_the_split_it_trained_with(tmp_path):
    """A run's folder records the split it read from the data root. Continued or evaluated
    later (run_split_first), it keeps that split even after the root's split files were
    replaced (before, the root's new files won: test frames could be training frames)."""
    from distinajax.data import synthetic
    from distinajax.data.splits import make_split, read_split, write_split

    root, run = tmp_path / "data", tmp_path / "run"
    synthetic.generate(root, frames=20, seed=16)
    cfg = DataConfig(dataset="kitti", root=str(root))
    logs: list[str] = []
    first, _ = load_splits(cfg, split_out=run, log=logs.append)
    recorded = {s: read_split(run, s) for s in ("train", "val", "test")}
    assert recorded == {s: [f.frame_id for f in first[s]] for s in recorded}
    ids = sorted(i for v in recorded.values() for i in v)
    write_split(root, make_split(ids, seed=3))  # someone re-splits the root
    again, _ = load_splits(cfg, split_out=run, log=logs.append, run_split_first=True)
    assert {s: [f.frame_id for f in again[s]] for s in again} == recorded
    assert any("the run's own split" in line and "differ" in line for line in logs)
    # other data, nothing written: a split made in memory, the run's folder untouched
    other = tmp_path / "other"
    synthetic.generate(other, frames=20, seed=17)
    for s in ("train", "val", "test"):
        (other / f"{s}.txt").unlink()
    before = {p.name: p.read_bytes() for p in run.iterdir()}
    got, _ = load_splits(DataConfig(dataset="kitti", root=str(other)), split_out=None,
                         log=logs.append, write_split_files=False)
    assert sum(len(v) for v in got.values()) == 20 and not list(other.glob("*.txt"))
    assert {p.name: p.read_bytes() for p in run.iterdir()} == before


# ---------------------------------------------------------------------------------------------
# Split files that share frames; image links that lead nowhere


def _write_splits(folder: Path, split: dict[str, list[int]]) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for name, ids in split.items():
        (folder / f"{name}.txt").write_text("".join(f"{i:06d}\n" for i in ids))


def test_train_frames_in_val_or_test_are_refused_unless_allowed(tmp_path):
    from distinajax.data.splits import overlap_note

    root = small_kitti(tmp_path / "kitti", 10)
    _write_splits(tmp_path / "s", {"train": [0, 1, 2, 3, 4, 5], "val": [5, 6, 7],
                                   "test": [3, 4, 8, 9]})
    cfg = DataConfig(dataset="kitti", root=str(root), split_dir=str(tmp_path / "s"))
    for splits in (("train", "val"), ("test",)):  # training, and evaluating the test split
        with pytest.raises(DatasetError) as info:
            load_splits(cfg, splits=splits, log=lambda s: None)
        text = str(info.value)
        assert str(tmp_path / "s" / "train.txt") in text and "test.txt" in text
        assert "val.txt shares 1 frame" in text and "test.txt shares 2 frames" in text
        assert "first: 000003, 000004" in text and "data.allow_split_overlap=true" in text
    # a split named in the config counts as well (here val is train itself)
    same = DataConfig(dataset="kitti", root=str(root), split_dir=str(tmp_path / "s"),
                      val_split="train", test_split="train")
    with pytest.raises(DatasetError, match="shares 6 frames"):
        load_splits(same, splits=("train",), log=lambda s: None)
    # other data than a run's own (evaluate.py --data): not the run's train split
    _, info = load_splits(cfg, splits=("test",), log=lambda s: None, write_split_files=False)
    assert info["split_overlap"] == {}
    # allowed on purpose (fitting the same frames): read, and stated in the info
    allowed = DataConfig(dataset="kitti", root=str(root), split_dir=str(tmp_path / "s"),
                         allow_split_overlap=True)
    frames, info = load_splits(allowed, log=lambda s: None)
    assert [f.frame_id for f in frames["val"]] == ["000005", "000006", "000007"]
    assert info["split_overlap"] == {"train&val": 1, "train&test": 2}
    assert info["split_overlap_allowed"] is True
    note = overlap_note(info)
    assert note and "1 of the 3 val frames" in note and "2 of the 4 test frames" in note
    # disjoint splits: nothing to state
    _write_splits(tmp_path / "d", {"train": [0, 1, 2, 3], "val": [4, 5], "test": [6, 7]})
    _, info = load_splits(DataConfig(dataset="kitti", root=str(root),
                                     split_dir=str(tmp_path / "d")), log=lambda s: None)
    assert info["split_overlap"] == {} and overlap_note(info) is None


def test_the_sample_fit_preset_allows_its_train_equals_test_splits():
    assert config_lib.load_preset("kitti_sample_fit").data.allow_split_overlap
    assert not config_lib.load_preset("tiny").data.allow_split_overlap
    config_lib.check_eval_overrides(["data.allow_split_overlap=true"])  # an older run's


def test_symlink_loop_in_the_image_folder_is_named_as_such(tmp_path):
    root = small_kitti(tmp_path / "kitti", 10)
    _write_splits(root, {"train": [0, 1, 2, 3, 4, 5], "val": [6, 7], "test": [8, 9]})
    loop = root / "image_2" / "000001.png"
    loop.unlink()
    loop.symlink_to(loop.name)  # points at itself
    broken = root / "image_2" / "000002.png"
    broken.unlink()
    broken.symlink_to(tmp_path / "gone.png")
    frames, info = load_splits(DataConfig(dataset="kitti", root=str(root)),
                               on_error="collect", log=lambda s: None)
    assert [f.frame_id for f in frames["train"]] == ["000000", "000003", "000004", "000005"]
    problems = {p[0]: p[3] for p in info["summaries"]["train"].problems}
    assert "symlink loop" in problems[str(loop)] and "no image" not in problems[str(loop)]
    assert "broken symlink" in problems[str(broken)] and "gone.png" in problems[str(broken)]
