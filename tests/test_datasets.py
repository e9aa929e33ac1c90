"""The dataset factory: clear errors for a missing root or an empty split; splits reused."""

from __future__ import annotations

import pytest

from distinajax import config as config_lib
from distinajax.config import ConfigError, DataConfig
from distinajax.data.datasets import DatasetError, load_splits
from distinajax.data.records import DataFormatError


def test_missing_kitti_root_is_a_clear_error(tmp_path):
    with pytest.raises(ConfigError, match="data.root is empty"):
        load_splits(DataConfig(dataset="kitti", root=""))
    with pytest.raises(DatasetError, match="no label_2/ and image_2/"):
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
