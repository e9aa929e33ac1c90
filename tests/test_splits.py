"""Splits: deterministic, disjoint, covering; split files written, read and checked."""

from __future__ import annotations

import numpy as np
import pytest

from distinajax.commands.data import main
from distinajax.data import DataFormatError, make_split, read_split, write_split

KITTI_IDS = [f"{i:06d}" for i in range(7481)]


def test_kitti_sizes_disjoint_covering_sorted():
    split = make_split(KITTI_IDS)
    # 7481 frames: val = floor(748.1) = 748, test = floor(1496.2) = 1496, train the rest.
    assert {k: len(v) for k, v in split.items()} == {"train": 5237, "val": 748, "test": 1496}
    train, val, test = (set(split[k]) for k in ("train", "val", "test"))
    assert not (train & val) and not (train & test) and not (val & test)
    assert train | val | test == set(KITTI_IDS)
    assert all(split[k] == sorted(split[k]) for k in split)


def test_deterministic_and_follows_the_documented_rule():
    a = make_split(KITTI_IDS)
    assert a == make_split(list(reversed(KITTI_IDS)))  # the input order does not matter
    assert a != make_split(KITTI_IDS, seed=17)
    # The rule: permute the sorted ids with default_rng(seed); train, then val, then test.
    order = np.random.default_rng(16).permutation(len(KITTI_IDS))
    shuffled = [KITTI_IDS[i] for i in order]
    assert a["val"] == sorted(shuffled[5237:5985]) and a["test"] == sorted(shuffled[5985:])
    # Pinned, so that a change of the rule (or of numpy's generator) shows up here.
    assert a["val"][:4] == ["000049", "000068", "000074", "000082"]
    assert a["test"][:4] == ["000005", "000006", "000010", "000012"]


@pytest.mark.parametrize(
    ("n", "fractions", "sizes"),
    [
        (30, (0.7, 0.1, 0.2), (21, 3, 6)),
        (0, (0.7, 0.1, 0.2), (0, 0, 0)),
        (1, (0.7, 0.1, 0.2), (1, 0, 0)),
        (9, (0.7, 0.1, 0.2), (8, 0, 1)),
        (100, (0.5, 0.21, 0.29), (50, 21, 29)),  # 100 * 0.29 is 28.999999999999996
        (10, (0.0, 0.0, 1.0), (0, 0, 10)),
    ],
)
def test_sizes_floor_with_remainder_to_train(n, fractions, sizes):
    split = make_split([str(i) for i in range(n)], fractions=fractions)
    assert (len(split["train"]), len(split["val"]), len(split["test"])) == sizes


@pytest.mark.parametrize("fractions", [(0.7, 0.2, 0.2), (0.5, 0.5), (1.2, -0.1, -0.1)])
def test_bad_fractions(fractions):
    with pytest.raises(ValueError, match="fractions"):
        make_split(KITTI_IDS[:10], fractions=fractions)


def test_duplicate_ids_rejected():
    with pytest.raises(ValueError, match="duplicates"):
        make_split(["000001", "000002", "000001"])


def test_write_read_round_trip(tmp_path):
    split = make_split(KITTI_IDS[:30])
    paths = write_split(tmp_path / "splits", split)
    assert sorted(p.name for p in paths) == ["test.txt", "train.txt", "val.txt"]
    assert (tmp_path / "splits" / "val.txt").read_text() == "000013\n000027\n000028\n"
    for name, ids in split.items():
        assert read_split(tmp_path / "splits", name) == ids


def test_user_supplied_files(tmp_path):
    text = b"# my split\r\n000003\r\n\r\n  000001  \r\n000002 # ok\r\n"
    (tmp_path / "mine.txt").write_bytes(text)
    assert read_split(tmp_path, "mine") == ["000003", "000001", "000002"]  # file order kept
    assert read_split(tmp_path, "mine.txt") == read_split(tmp_path, str(tmp_path / "mine.txt"))

    (tmp_path / "dup.txt").write_text("000001\n000002\n000001\n")
    with pytest.raises(DataFormatError) as info:
        read_split(tmp_path, "dup")
    assert (info.value.path, info.value.line) == (str(tmp_path / "dup.txt"), 3)
    (tmp_path / "spaces.txt").write_text("000001\n000002 000003\n")
    with pytest.raises(DataFormatError) as info:
        read_split(tmp_path, "spaces")
    assert info.value.line == 2


def test_missing_and_empty_files_are_clear(tmp_path):
    (tmp_path / "train.txt").write_text("000001\n")
    with pytest.raises(FileNotFoundError) as info:
        read_split(tmp_path, "val")
    message = str(info.value)
    assert str(tmp_path / "val.txt") in message and "train.txt" in message
    (tmp_path / "test.txt").write_text("\n# nothing\n")
    with pytest.raises(DataFormatError, match="no frame ids"):
        read_split(tmp_path, "test")


def test_split_command(tmp_path, capsys):
    root = tmp_path / "kitti"
    (root / "label_2").mkdir(parents=True)
    for i in range(30):
        (root / "label_2" / f"{i:06d}.txt").write_text("")
    assert main(["split", str(root), "--out", str(tmp_path / "out")]) == 0
    assert "val.txt: 3 frames" in capsys.readouterr().out
    assert read_split(tmp_path / "out", "val") == ["000013", "000027", "000028"]
    assert main(["split", str(root), "--seed", "3", "--fractions", "0.5,0.25,0.25"]) == 0
    assert len(read_split(root, "test")) == 7  # default --out is ROOT
    assert main(["split", str(tmp_path / "nowhere")]) == 1
    assert main(["split", str(root), "--fractions", "0.5,0.6,0.1"]) == 2


@pytest.mark.parametrize(("fractions", "frames", "empty"), [
    ("1,0,0", 30, "val and test"),
    ("0.9,0.1,0", 30, "test"),
    ("0.9,0.05,0.05", 10, "val and test"),  # floor(10 * 0.05) = 0
])
def test_split_command_refuses_fractions_that_leave_a_split_empty(tmp_path, capsys, fractions,
                                                                  frames, empty):
    root = tmp_path / "kitti"
    (root / "label_2").mkdir(parents=True)
    for i in range(frames):
        (root / "label_2" / f"{i:06d}.txt").write_text("")
    assert main(["split", str(root), "--fractions", fractions]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"--fractions {fractions}" in err
    assert f"leaves {empty} empty" in err and f"{frames} frames" in err
    assert "nothing was written" in err and not list(root.glob("*.txt"))


@pytest.mark.parametrize("fractions", ["0.6,-0.1,0.5", "0.5,0.2,0.2", "nan,0.5,0.5",
                                       "inf,0,0", "0.5,0.5"])
def test_split_command_refuses_fractions_that_are_no_shares(tmp_path, capsys, fractions):
    root = tmp_path / "kitti"
    (root / "label_2").mkdir(parents=True)
    for i in range(30):
        (root / "label_2" / f"{i:06d}.txt").write_text("")
    assert main(["split", str(root), "--fractions", fractions]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"--fractions {fractions}" in err
    assert "nothing was written" in err and not list(root.glob("*.txt"))
    with pytest.raises(ValueError, match="need 3 finite values >= 0 that sum to 1"):
        make_split(range(30), fractions=[float(f) for f in fractions.split(",")])


def test_write_split_is_atomic_per_file(tmp_path, monkeypatch):
    write_split(tmp_path, {"train": ["a"], "val": ["b"]})
    import os

    def no_space(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", no_space)
    with pytest.raises(OSError):
        write_split(tmp_path, {"train": ["c", "d"], "val": ["e"]})
    assert (tmp_path / "train.txt").read_text() == "a\n"  # the old file, whole
    assert sorted(p.name for p in tmp_path.iterdir()) == ["train.txt", "val.txt"]
