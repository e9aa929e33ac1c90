"""The synthetic KITTI-format scene generator: files, labels vs geometry, statistics, caching."""

from __future__ import annotations

import collections
import hashlib
import json
import math
import re
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np
import pytest

from distinajax.config import KITTI_CLASSES
from distinajax.data import DataFormatError, read_calib_p2, read_kitti, read_split
from distinajax.data import synthetic as syn

FRAMES = 12
SEED = 16
VEHICLES = ("Car", "Van", "Truck", "Tram", "Misc")
PERSONS = ("Pedestrian", "Cyclist", "Person_sitting")
SHARED_CSV = (Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti_labels"
              / "kitti_train_labels.csv")  # fmt: skip


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    root = tmp_path_factory.mktemp("synthetic") / "set"
    stats = syn.generate(root, FRAMES, seed=SEED)
    return root, stats


def parse_labels(root: Path) -> dict[str, list[list[str]]]:
    return {
        p.stem: [line.split() for line in p.read_text().splitlines() if line.strip()]
        for p in sorted((root / "label_2").glob("*.txt"))
    }


class Obj(NamedTuple):
    """One non-DontCare label line."""

    frame: str
    cls: str
    truncated: float
    occluded: int
    alpha: float
    box: np.ndarray  # [4] x1 y1 x2 y2
    dims: tuple[float, float, float]  # h w l
    loc: tuple[float, float, float]  # x y z
    ry: float

    def corners(self) -> np.ndarray:
        return syn.box_corners(*self.dims, *self.loc, self.ry)

    def where(self) -> str:
        return f"{self.frame} {self.cls} z={self.loc[2]} box={self.box}"


def objects(root: Path) -> list[Obj]:
    out = []
    for fid, lines in parse_labels(root).items():
        for t in lines:
            if t[0] != "DontCare":
                v = [float(x) for x in t[1:]]
                out.append(Obj(fid, t[0], v[0], int(v[1]), v[2], np.array(v[3:7]),
                               tuple(v[7:10]), tuple(v[10:13]), v[13]))  # fmt: skip
    return out


def projected_extent(obj: Obj) -> np.ndarray:
    """Frame-clipped image extent [4] of the projected 3D box."""
    uv = syn.project(obj.corners())
    ext = np.concatenate([uv.min(0), uv.max(0)])
    return np.clip(ext, 0, [syn.IMAGE_W - 1, syn.IMAGE_H - 1] * 2)


def digests(root: Path, frames: range | None = None) -> dict[str, str]:
    out = {}
    for sub, ext in (("image_2", "png"), ("label_2", "txt"), ("calib", "txt")):
        for p in sorted((root / sub).glob(f"*.{ext}")):
            if frames is None or int(p.stem) in frames:
                out[f"{sub}/{p.name}"] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


# ---------------------------------------------------------------------------------------------
# Files and the reader


def test_layout_and_reader_round_trip(dataset):
    root, stats = dataset
    ids = [f"{i:06d}" for i in range(FRAMES)]
    for sub, ext in (("image_2", ".png"), ("label_2", ".txt"), ("calib", ".txt")):
        assert sorted(p.name for p in (root / sub).iterdir()) == [i + ext for i in ids]
    frames, summary = read_kitti(root, on_error="raise", verify_images=True)
    assert [f.frame_id for f in frames] == ids
    labels = parse_labels(root)
    for frame in frames:
        lines = labels[frame.frame_id]
        assert frame.image_size == (syn.IMAGE_H, syn.IMAGE_W)
        assert frame.num_objects == sum(t[0] != "DontCare" for t in lines)
        assert len(frame.ignore_boxes) == sum(t[0] == "DontCare" for t in lines)
        names = [KITTI_CLASSES[i] for i in frame.labels]
        assert names == [t[0] for t in lines if t[0] != "DontCare"]
        np.testing.assert_allclose(frame.distances, [float(t[13]) for t in lines
                                                     if t[0] != "DontCare"], atol=1e-5)
        np.testing.assert_array_equal(frame.calib_p2, syn.P2)
    assert summary.frames == FRAMES and summary.rejected_frames == 0
    assert sum(f.num_objects for f in frames) == stats["objects"]
    # Splits: every frame in exactly one of train/val/test, 70/10/20.
    split = {name: read_split(root, name) for name in ("train", "val", "test")}
    assert sorted(sum(split.values(), [])) == ids
    assert [len(split[n]) for n in ("train", "val", "test")] == [9, 1, 2]


def test_label_and_calib_format(dataset):
    root, _ = dataset
    num = r"-?\d+\.\d\d"
    obj = re.compile(rf"^[A-Za-z_]+ {num} [0-3] {num}( {num}){{11}}$")
    dontcare = re.compile(rf"^DontCare -1 -1 -10( {num}){{4}} -1 -1 -1 -1000 -1000 -1000 -10$")
    n = 0
    for p in (root / "label_2").glob("*.txt"):
        text = p.read_text()
        assert text == "" or text.endswith("\n")
        for line in text.splitlines():
            assert (dontcare if line.startswith("DontCare") else obj).match(line), line
            n += 1
    assert n > FRAMES  # several objects a frame
    calib = (root / "calib" / "000000.txt").read_text().splitlines()
    assert [c.split(":")[0] for c in calib if c] == ["P0", "P1", "P2", "P3", "R0_rect",
                                                     "Tr_velo_to_cam", "Tr_imu_to_velo"]
    assert [len(c.split()) - 1 for c in calib if c] == [12, 12, 12, 12, 9, 12, 12]
    p2 = read_calib_p2(root / "calib" / "000000.txt")
    assert p2[0, 0] == pytest.approx(721.5377) and p2[0, 2] == pytest.approx(609.5593)
    assert p2[1, 2] == pytest.approx(172.854) and p2[2, 3] == pytest.approx(0.002745884)


# ---------------------------------------------------------------------------------------------
# Labels follow from the geometry


def test_boxes_match_projected_3d_boxes(dataset):
    root, _ = dataset
    checked = {"exact": 0, "inside": 0}
    for obj in objects(root):
        if obj.corners()[:, 2].min() < 1.0:
            continue  # reaches behind the camera: no finite projection to compare with
        box, ext = obj.box, projected_extent(obj)
        where = f"{obj.where()} projected {ext.round(1)}"
        # Visible pixels always lie inside the projected 3D box.
        assert np.all(box[:2] >= ext[:2] - 1.5) and np.all(box[2:] <= ext[2:] + 1.5), where
        checked["inside"] += 1
        if obj.truncated or obj.occluded:
            continue
        # Fully visible: left, right and bottom edge are the 3D box's; the top of rounded
        # roofs (cabins, windscreens) may sit a little below the box's top corner.
        height = box[3] - box[1]
        if obj.cls in VEHICLES:
            assert np.all(np.abs(box[[0, 2, 3]] - ext[[0, 2, 3]]) <= 2.0), where
            assert abs(box[1] - ext[1]) <= 2.0 + 0.05 * height, where
        else:  # people are narrower than their box; head and feet reach its top and bottom
            assert abs(box[1] - ext[1]) <= 2.0 + 0.03 * height, where
            assert abs(box[3] - ext[3]) <= 2.0 + 0.05 * height, where
        checked["exact"] += 1
    assert checked["exact"] >= FRAMES and checked["inside"] >= 2 * FRAMES, checked


def test_pinhole_distance(dataset):
    root, _ = dataset
    f, cy = syn.FOCAL, syn.P2[1, 2]
    t1, t2 = syn.P2[1, 3], syn.P2[2, 3]
    n_ground = 0
    for obj in objects(root):
        if obj.truncated or obj.occluded:
            continue
        box, h, z = obj.box, obj.dims[0], obj.loc[2]
        corners = obj.corners()
        z_near = corners[:, 2].min()
        if obj.cls in VEHICLES:
            # The bottom edge is the ground contact of the nearest corner: on a flat ground
            # 1.65 m below the camera its row gives that corner's depth.
            z_ground = (f * syn.CAMERA_HEIGHT + t1 - box[3] * t2) / (box[3] - cy)
            tol = max(0.03, 1.5 / (box[3] - cy))  # 3 %, or 1.5 px for far objects
            assert z_ground == pytest.approx(z_near, rel=tol), (obj.where(), z_ground, z_near)
            n_ground += 1
        elif corners[:, 2].max() - z_near < 0.06 * z:
            # A thin upright object: its image height is f * H / z.
            z_est = f * h / (box[3] - box[1])
            assert z_est == pytest.approx(z, rel=0.06), (obj.where(), z_est)
    assert n_ground >= 5, n_ground


def test_alpha_and_rotation_consistent(dataset):
    root, _ = dataset
    for obj in objects(root):
        x, _, z = obj.loc
        expected = obj.ry - math.atan2(x, z)
        diff = (obj.alpha - expected + math.pi) % (2 * math.pi) - math.pi
        assert abs(diff) <= 0.0051, (obj.where(), obj.alpha, expected)
        assert -math.pi <= obj.alpha <= math.pi and -math.pi <= obj.ry <= math.pi


def test_truncation_and_occlusion(dataset):
    root, _ = dataset
    codes = collections.Counter()
    for obj in objects(root):
        trunc = obj.truncated
        assert 0.0 <= trunc <= 1.0 and obj.occluded in (0, 1, 2)
        codes[obj.occluded] += 1
        corners = obj.corners()
        if corners[:, 2].min() < syn.Z_NEAR:
            assert trunc > 0.5
            continue
        uv = syn.project(corners)
        outside = max(-uv[:, 0].min(), -uv[:, 1].min(), uv[:, 0].max() - (syn.IMAGE_W - 1),
                      uv[:, 1].max() - (syn.IMAGE_H - 1))  # fmt: skip
        if trunc == 0:  # under 0.5 % of the projected box outside
            assert outside < 3.0, (obj.where(), outside)
        else:
            assert outside > -1.0, (obj.where(), trunc, outside)
        assert (obj.box[3] - obj.box[1]) >= syn.MIN_BOX_HEIGHT
    assert codes[0] > 0 and codes[1] + codes[2] > 0, codes  # occlusion happens


def test_every_visible_object_is_labelled_and_small_ones_are_dontcare():
    seen = collections.Counter()
    for index in range(4):
        rng = np.random.default_rng([SEED, index])
        scene = syn.sample_scene(rng)
        layout = syn.sample_objects(rng, scene)
        ids: list[np.ndarray] = []
        image, labels = syn.render_scene(scene, layout, rng, ids_out=ids)
        visible = set(np.unique(ids[0]).tolist()) - {0}

        # a sliver one pixel wide or high is a box of no area: not labelled
        masks = {k: ids[0] == k for k in visible}
        slivers = {k for k, m in masks.items() if m.any(0).sum() == 1 or m.any(1).sum() == 1}
        assert {lab.index + 1 for lab in labels} == visible - slivers
        for lab in labels:
            x1, y1, x2, y2 = lab.box
            mask = ids[0] == lab.index + 1
            rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
            assert (x1, y1, x2, y2) == (cols[0], rows[0], cols[-1], rows[-1])
            small = (y2 - y1) < syn.MIN_BOX_HEIGHT or (x2 - x1) < 2
            dontcare = small or lab.visible < syn.MIN_VISIBLE or lab.loc[2] < syn.MIN_DEPTH
            assert (lab.type == "DontCare") == dontcare
            seen[lab.type == "DontCare"] += 1
            # DontCare objects stay drawn: their pixels are in the id buffer and the image.
            if lab.type == "DontCare":
                assert mask.sum() > 0
    assert seen[False] > 4 * 3


# ---------------------------------------------------------------------------------------------
# Layout statistics (no rendering)


def test_layout_statistics_follow_kitti():
    layouts = [syn.sample_layout(SEED, i)[1] for i in range(200)]
    counts = np.array([len(objs) for objs in layouts])
    z = np.array([o.z for objs in layouts for o in objs])
    classes = collections.Counter(o.cls for objs in layouts for o in objs)
    assert 4.5 <= counts.mean() <= 6.0 and counts.max() <= 22
    p5, p50, p95 = np.percentile(z, [5, 50, 95])
    assert 4.5 <= p5 <= 7.5 and 21.0 <= p50 <= 28.5 and 54.0 <= p95 <= 70.0, (p5, p50, p95)
    assert z.max() <= 85.0 and z.min() >= 3.0
    share = {c: n / sum(classes.values()) for c, n in classes.items()}
    assert 0.62 <= share["Car"] <= 0.80, share
    order = [c for c, _ in classes.most_common()]
    assert order[:2] == ["Car", "Pedestrian"], order
    assert set(order) <= set(syn.CLASS_DIMS)
    # Sizes: class means near KITTI's.
    for cls in ("Car", "Pedestrian", "Van"):
        dims = np.array([(o.h, o.w, o.l) for objs in layouts for o in objs if o.cls == cls])
        np.testing.assert_allclose(dims.mean(0), syn.CLASS_DIMS[cls][0], rtol=0.08)
    # Objects stand on the ground, with no two footprints overlapping.
    for objs in layouts[:50]:
        assert all(o.y == syn.CAMERA_HEIGHT for o in objs)
        prints = [o.footprint() for o in objs]
        for i in range(len(prints)):
            for j in range(i):
                assert syn.scene._separating_axis(prints[i], prints[j]) is not None


def test_quickstart_mix_holds_its_classes_distances_and_counts_and_kitti_s_is_unchanged(
        tmp_path):
    layouts = [syn.sample_layout(SEED, i, syn.QUICKSTART_MIX)[1] for i in range(100)]
    counts = np.array([len(objs) for objs in layouts])
    z = np.array([o.z for objs in layouts for o in objs])
    classes = collections.Counter(o.cls for objs in layouts for o in objs)
    assert set(classes) == {"Car", "Pedestrian", "Cyclist"}, classes
    share = {c: n / sum(classes.values()) for c, n in classes.items()}
    # 60 / 20 / 20 % drawn (KITTI: 82 / 13 / 5 % of these three classes)
    assert 0.5 < share["Car"] < 0.7 and min(share.values()) > 0.12, share
    assert z.min() >= 4.0 and z.max() <= 32.0 and counts.max() <= 8
    assert counts.mean() > 4.0  # 3-8 drawn; a crowded road may leave one out
    # The scenes (road, look) are those of KITTI's mix: only the objects differ.
    scene_q = syn.sample_layout(SEED, 3, syn.QUICKSTART_MIX)[0]
    scene_k = syn.sample_layout(SEED, 3)[0]
    assert scene_q.kind == scene_k.kind and scene_q.lane_w == scene_k.lane_w
    # A set made with one mix is not the other's: its manifest key names the mix, and a
    # KITTI-mix set keeps the key it had before mixes existed (no "mix" entry).
    syn.generate(tmp_path / "q", frames=2, seed=SEED, mix="quickstart")
    syn.generate(tmp_path / "k", frames=2, seed=SEED)
    assert syn.read_manifest(tmp_path / "q")["key"]["mix"] == "quickstart"
    assert "mix" not in syn.read_manifest(tmp_path / "k")["key"]
    assert not syn.is_complete(tmp_path / "q", frames=2, seed=SEED)
    assert syn.is_complete(tmp_path / "q", frames=2, seed=SEED, mix="quickstart")
    # The key holds what the mix draws, not only its name: a set made before the mix's
    # shares changed is not complete for it (generate() makes it again).
    manifest_path = tmp_path / "q" / syn.MANIFEST
    manifest = json.loads(manifest_path.read_text())
    assert manifest["key"]["mix_spec"] == syn.QUICKSTART_MIX.spec()
    manifest["key"]["mix_spec"]["class_counts"] = {"Car": 4.0, "Pedestrian": 3.0, "Cyclist": 3.0}
    manifest_path.write_text(json.dumps(manifest))
    assert not syn.is_complete(tmp_path / "q", frames=2, seed=SEED, mix="quickstart")
    # Evaluation refuses to replace it and says why; training makes it again.
    from distinajax.config import DataConfig
    from distinajax.data.datasets import ensure_synthetic
    from distinajax.data.records import DatasetError
    cfg = DataConfig(cache_dir=str(tmp_path / "q"), synthetic_frames=2, synthetic_mix="quickstart")
    with pytest.raises(DatasetError, match="the quickstart mix's shares or distances as they"):
        ensure_synthetic(cfg, SEED, log=lambda s: None, replace=False)
    logs: list[str] = []
    ensure_synthetic(cfg, SEED, log=logs.append)
    assert syn.is_complete(tmp_path / "q", frames=2, seed=SEED, mix="quickstart")
    assert any("made with other settings" in ln and "they are replaced" in ln for ln in logs)
    with pytest.raises(ValueError, match="unknown object mix 'nope'"):
        syn.generate(tmp_path / "x", frames=2, seed=SEED, mix="nope")


# ---------------------------------------------------------------------------------------------
# Determinism and caching


def test_deterministic_and_parallel_identical(dataset, tmp_path):
    root, _ = dataset
    again = tmp_path / "again"
    syn.generate(again, FRAMES, seed=SEED)
    assert digests(again) == digests(root)
    assert all((again / f"{n}.txt").read_bytes() == (root / f"{n}.txt").read_bytes()
               for n in ("train", "val", "test"))  # fmt: skip
    # Frames depend only on (seed, index): a smaller set made by two processes matches.
    parallel = tmp_path / "parallel"
    syn.generate(parallel, 3, seed=SEED, workers=2)
    assert digests(parallel) == digests(root, range(3))
    other = tmp_path / "other"
    syn.generate(other, 2, seed=SEED + 1)
    assert (other / "image_2" / "000000.png").read_bytes() != (
        root / "image_2" / "000000.png").read_bytes()  # fmt: skip


def test_cache_is_reused_and_half_written_sets_are_redone(dataset, tmp_path, monkeypatch):
    root, stats = dataset
    assert syn.is_complete(root, FRAMES, seed=SEED)
    assert not syn.is_complete(root, FRAMES + 1, seed=SEED)
    assert not syn.is_complete(root, FRAMES, seed=SEED + 1)
    before = (root / "image_2" / "000000.png").stat().st_mtime_ns
    cached = syn.generate(root, FRAMES, seed=SEED)
    assert cached["cached"] and cached["objects"] == stats["objects"]
    assert (root / "image_2" / "000000.png").stat().st_mtime_ns == before
    manifest = json.loads((root / syn.MANIFEST).read_text())
    assert manifest["key"]["seed"] == SEED and manifest["stats"]["frames"] == FRAMES

    small = tmp_path / "small"
    syn.generate(small, 2, seed=SEED)
    write_frame = syn.cache._write_frame

    def killed_at_frame_3(out, seed, index, layout, *camera):
        if index == 3:
            raise KeyboardInterrupt  # as if killed while writing a larger set
        return write_frame(out, seed, index, layout, *camera)

    monkeypatch.setattr(syn.cache, "_write_frame", killed_at_frame_3)
    with pytest.raises(KeyboardInterrupt):
        syn.generate(small, 5, seed=SEED)
    monkeypatch.setattr(syn.cache, "_write_frame", write_frame)
    (small / "label_2" / "000002.txt").write_text("garbage")
    assert not syn.is_complete(small, 5, seed=SEED) and not syn.is_complete(small, 2, seed=SEED)
    # The interrupted run's manifest still claims its files: the folder is the generator's.
    redone = syn.generate(small, 2, seed=SEED)  # regenerates, and drops the stale frame
    assert not redone["cached"] and syn.is_complete(small, 2, seed=SEED)
    assert sorted(p.name for p in (small / "label_2").iterdir()) == ["000000.txt", "000001.txt"]
    assert digests(small) == digests(root, range(2))
    manifest = json.loads((small / syn.MANIFEST).read_text())
    assert manifest["complete"] is True and sorted(manifest["files"]) == sorted(
        syn.frame_files(2))


def test_cli_prints_frames_per_second(tmp_path, capsys):
    assert syn.main(["--out", str(tmp_path / "cli"), "--frames", "2", "--seed", "3"]) == 0
    out = capsys.readouterr().out
    assert re.search(r"2 frames in [\d.]+ s: [\d.]+ frames/s", out), out
    assert syn.is_complete(tmp_path / "cli", 2, seed=3)


# ---------------------------------------------------------------------------------------------
# Never overwrites data


def tree_bytes(root: Path) -> dict[str, bytes]:
    """Every file under root (relative path -> content), and every folder (-> b"<dir>")."""
    return {p.relative_to(root).as_posix(): (b"<dir>" if p.is_dir() else p.read_bytes())
            for p in sorted(root.rglob("*"))}  # fmt: skip


def fake_kitti(root: Path) -> Path:
    """A small real-looking KITTI folder: one label file, one PNG, one calib file."""
    (root / "label_2").mkdir(parents=True)
    (root / "image_2").mkdir()
    (root / "calib").mkdir()
    (root / "label_2" / "000000.txt").write_text(
        "Car 0.00 0 -1.58 587.01 173.33 614.12 200.12 1.65 1.67 3.64 -0.65 1.71 46.70 -1.59\n")
    image = np.random.default_rng(0).integers(0, 255, (30, 90, 3), dtype=np.uint8)
    assert cv2.imwrite(str(root / "image_2" / "000000.png"), image)
    (root / "calib" / "000000.txt").write_text(syn.calib_text())
    return root


def test_cli_refuses_a_folder_it_did_not_make_and_changes_no_byte(tmp_path, capsys):
    kitti = fake_kitti(tmp_path / "kitti")
    before = tree_bytes(kitti)
    assert syn.main(["--out", str(kitti), "--frames", "3"]) == 1
    err = capsys.readouterr().err
    assert str(kitti) in err and "calib/000000.txt" in err and "empty or new folder" in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert tree_bytes(kitti) == before
    # --overwrite does not change that, and neither does the Python API.
    assert syn.main(["--out", str(kitti), "--frames", "3", "--overwrite"]) == 1
    with pytest.raises(syn.ForeignFolderError) as info:
        syn.generate(kitti, 3, seed=SEED)
    assert info.value.folder == kitti and info.value.first == "calib/000000.txt"
    assert tree_bytes(kitti) == before
    # A lone file is refused too, and a file given as --out.
    lone = tmp_path / "notes"
    lone.mkdir()
    (lone / "todo.txt").write_text("mine")
    assert syn.main(["--out", str(lone), "--frames", "1"]) == 1
    assert tree_bytes(lone) == {"todo.txt": b"mine"}
    assert syn.main(["--out", str(lone / "todo.txt"), "--frames", "1"]) == 1
    assert "is a file, not a folder" in capsys.readouterr().err
    assert (lone / "todo.txt").read_text() == "mine"


def test_regenerating_its_own_folder_touches_only_its_files(tmp_path):
    own = tmp_path / "own"
    (own / "image_2").mkdir(parents=True)  # empty folders count as empty
    syn.generate(own, 3, seed=SEED)
    syn.generate(own, 2, seed=SEED + 1)  # other settings: regenerates, drops frame 2
    assert syn.is_complete(own, 2, seed=SEED + 1)
    assert sorted(p.name for p in (own / "image_2").iterdir()) == ["000000.png", "000001.png"]
    # A file the generator did not write, anywhere inside: refused, nothing changed.
    (own / "label_2" / "000007.txt").write_text("a real label")
    before = tree_bytes(own)
    with pytest.raises(syn.ForeignFolderError, match="label_2/000007.txt"):
        syn.generate(own, 4, seed=SEED)
    assert tree_bytes(own) == before
    (own / "label_2" / "000007.txt").unlink()
    # A damaged manifest makes the folder foreign as well: it no longer says what is ours.
    manifest = (own / syn.MANIFEST).read_text()
    (own / syn.MANIFEST).write_text("{not json")
    with pytest.raises(syn.ForeignFolderError, match=syn.MANIFEST):
        syn.generate(own, 2, seed=SEED)
    (own / syn.MANIFEST).write_text(manifest)
    assert syn.generate(own, 2, seed=SEED + 1)["cached"]


def test_manifest_without_file_list_still_marks_the_folder_as_its_own(tmp_path):
    own = tmp_path / "old"
    syn.generate(own, 2, seed=SEED)
    manifest = json.loads((own / syn.MANIFEST).read_text())
    for key in ("files", "complete", "generator"):  # as written by the first version
        del manifest[key]
    (own / syn.MANIFEST).write_text(json.dumps(manifest))
    assert syn.is_complete(own, 2, seed=SEED)
    assert syn.check_output_folder(own) == set(syn.frame_files(2))
    assert not syn.generate(own, 1, seed=SEED)["cached"]
    assert sorted(p.name for p in (own / "calib").iterdir()) == ["000000.txt"]


def test_bad_layouts_csv_names_file_and_line(tmp_path, capsys):
    layouts = tmp_path / "layouts.csv"
    layouts.write_text("filename,label,dim_height,dim_width,dim_length,loc_x,loc_y,loc_z,"
                       "rotation_y\n000000,Car,1.5,1.6,3.9,0,1.65,20,0\n"
                       "000001,Car,tall,1.6,3.9,0,1.65,20,0\n")
    with pytest.raises(DataFormatError) as info:
        syn.load_kitti_layouts(layouts)
    assert (info.value.path, info.value.line, info.value.field) == (str(layouts), 3,
                                                                    "dim_height")
    out = tmp_path / "out"
    assert syn.main(["--out", str(out), "--frames", "1", "--layouts", str(layouts)]) == 2
    assert f"{layouts}:3" in capsys.readouterr().err and not out.exists()
    layouts.write_text("filename,label\n000000,Car\n")
    with pytest.raises(DataFormatError, match="lacks the columns"):
        syn.load_kitti_layouts(layouts)


# ---------------------------------------------------------------------------------------------
# Layouts from real KITTI labels


@pytest.mark.real_data
def test_layouts_from_kitti_csv(tmp_path):
    if not SHARED_CSV.is_file():
        pytest.skip(f"real data not found at {SHARED_CSV} (expected ../shared/data)")
    groups = syn.load_kitti_layouts(SHARED_CSV)
    assert len(groups) == 7481 and sum(len(objs) for _, objs in groups) == 40570
    assert groups[0][0] == "000000" and groups[0][1][0].cls == "Pedestrian"
    root = tmp_path / "kitti_layouts"
    syn.generate(root, 4, seed=SEED, layouts_csv=SHARED_CSV)
    assert syn.is_complete(root, 4, seed=SEED, layouts_csv=SHARED_CSV)
    assert not syn.is_complete(root, 4, seed=SEED)
    frames, _ = read_kitti(root, on_error="raise")
    assert len(frames) == 4
    sources = json.loads((root / syn.MANIFEST).read_text())["sources"]
    by_name = dict(groups)
    n = 0
    labels = parse_labels(root)
    for i, fid in enumerate(sorted(labels)):
        layout = {(o.cls, o.h, o.w, o.l, o.x, o.y, o.z, o.ry) for o in by_name[sources[i]]}
        assert len(labels[fid]) <= len(layout)
        for t in labels[fid]:
            if t[0] != "DontCare":  # KITTI's exact geometry, labels recomputed from the image
                key = (t[0], *(float(v) for v in t[8:15]))
                assert key in layout, (fid, t)
                n += 1
    assert n >= 4
