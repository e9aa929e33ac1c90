"""Camera-aware distance (model.camera_aware, camera.py): the decode with each image's focal
length, the focal sources (data/focal_sources.py: KITTI calib, JSON sidecar, predict's
--focal, the default), the focal after the pipeline's resize and scale augmentation, the
config rules, and the scene generator's configurable camera. The CSV focal column is tested
in test_csv_format.py, the export with a focal input in test_export.py."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from distinajax import config as config_lib
from distinajax.camera import make_to_metres, to_metres
from distinajax.config import ConfigError
from distinajax.data import pipeline as P
from distinajax.data import read_kitti
from distinajax.data import synthetic as syn
from distinajax.data.focal_sources import (
    KITTI_FOCAL,
    frame_focal,
    read_sidecar_focal,
    reference_focal,
    require_focals,
)
from distinajax.data.records import DataFormatError, DatasetError
from distinajax.decode import make_decode_fn
from distinajax.inference.program import camera_to_metres
from distinajax.losses import make_detection_loss


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    """Frames 0-2 of seed 16 through KITTI's camera and through focal x0.6 and x1.5."""
    out = {}
    for k in (1.0, 0.6, 1.5):
        root = tmp_path_factory.mktemp(f"cam{k}")
        syn.generate(root, frames=3, seed=16, camera=syn.KITTI_CAMERA.scaled(k))
        out[k] = root
    return out


def _aware(cfg: config_lib.Config, **data) -> config_lib.Config:
    return config_lib.replace(cfg, model={"camera_aware": True}, data=data)


# ------------------------------------------------------------------------------ decode


def test_decode_gives_metres_of_each_images_own_focal_length():
    """Raw outputs are metres of the reference camera: an image with focal 1.5 f_ref gets
    1.5x the distance and the sigma; one with f_ref keeps them; padding (focal 0) is finite."""
    anchors = np.array([[0, 0, 8, 8], [4, 4, 16, 16]], np.float32)
    decode = make_decode_fn(anchors, np.array([3, 3]), (32, 32), pre_nms_topk=2)
    raw = {"cls_logits": jnp.array([[[2.0], [1.0]]] * 3),
           "box_deltas": jnp.zeros((3, 2, 4)),
           "distance": jnp.array([[10.0, 20.0]] * 3),
           "distance_log_scale": jnp.log(jnp.array([[1.0, 2.0]] * 3))}
    f_ref = 240.0
    out = jax.device_get(decode(make_to_metres(True, f_ref)(raw, jnp.array([240.0, 360.0, 0.0]))))
    np.testing.assert_allclose(out["distances"], [[10, 20], [15, 30], [10, 20]], rtol=1e-6)
    np.testing.assert_allclose(out["sigmas"], [[1, 2], [1.5, 3], [1, 2]], rtol=1e-6)
    plain = make_to_metres(False, 0.0)
    assert plain(raw, jnp.array([1.0, 2.0, 3.0])) is raw  # plain model: untouched, bit for bit


def test_loss_sees_metres_so_any_distance_loss_works_unchanged():
    cfg = config_lib.LossConfig(distance_loss="l1")
    loss = make_detection_loss(cfg)
    raw = {"cls_logits": jnp.zeros((2, 3, 1)), "box_deltas": jnp.zeros((2, 3, 4)),
           "distance": jnp.array([[10.0, 11.0, 12.0], [10.0, 11.0, 12.0]])}
    targets = {"labels": jnp.array([[0, -1, 0], [0, 0, -1]]), "box": jnp.zeros((2, 3, 4)),
               "distance": jnp.array([[20.0, 0.0, 18.0], [5.0, 5.5, 0.0]])}
    scale = jnp.array([2.0, 0.5])
    got = loss(to_metres(raw, scale), targets)[1]["distance"]
    by_hand = (abs(20 - 20) + abs(24 - 18)) / 2 / 2 + (abs(5 - 5) + abs(5.5 - 5.5)) / 2 / 2
    assert float(got) == pytest.approx(by_hand)


def test_a_kitti_calibrated_frame_has_focal_scale_one(scenes, tiny_config):
    """The default reference focal is KITTI's focal at the run's canvas, so the camera-aware
    model on KITTI-calibrated frames trains on exactly the plain model's numbers."""
    cfg = _aware(tiny_config)
    frames, _ = read_kitti(scenes[1.0])
    ex = P.load_example(frames[0], cfg.data)
    assert float(ex["focal"]) == pytest.approx(KITTI_FOCAL * float(ex["scale"]), rel=1e-6)
    ref = reference_focal(cfg.model, cfg.data)
    assert np.float32(ex["focal"]) / np.float32(ref) == 1.0
    raw = {"distance": jnp.array([[7.0]])}
    out = jax.jit(camera_to_metres(cfg))(raw, jnp.asarray(ex["focal"])[None])
    assert float(out["distance"][0, 0]) == 7.0  # exactly: jitted, a constant reference
    assert camera_to_metres(tiny_config) is None
    explicit = config_lib.replace(cfg, model={"reference_focal": 100.0})
    assert reference_focal(explicit.model, explicit.data) == 100.0


def test_pipeline_focal_follows_the_resize_and_scale_augmentation(scenes, tiny_config):
    frames, _ = read_kitti(scenes[0.6])
    f = frame_focal(frames[0])
    assert f == pytest.approx(0.6 * KITTI_FOCAL)  # calib P2[0, 0] of the generated camera
    base = P.load_example(frames[0], tiny_config.data)
    jit = dataclasses.replace(tiny_config.data, scale_jitter=(0.5, 0.5), hflip_prob=1.0)
    ex = P.load_example(frames[0], jit, np.random.default_rng(0), train=True)
    assert float(ex["scale"]) == pytest.approx(0.5 * float(base["scale"]), rel=1e-6)
    assert float(ex["focal"]) == pytest.approx(0.5 * float(base["focal"]), rel=1e-6)
    assert float(ex["focal"]) == pytest.approx(f * float(ex["scale"]), rel=1e-6)
    assert float(P.padding_example(tiny_config.data)["focal"]) == 0.0


# ------------------------------------------------------------------------------ sources


def test_a_frame_without_focal_is_refused_unless_a_default_is_given(scenes, tiny_config,
                                                                     tmp_path):
    frames, _ = read_kitti(scenes[1.0])
    bare = [dataclasses.replace(f, calib_p2=None) for f in frames]
    assert require_focals(bare, tiny_config) == bare  # a plain model needs none
    with pytest.raises(DatasetError) as e:
        require_focals(bare, _aware(tiny_config))
    assert bare[0].image_path in str(e.value) and "data.default_focal" in str(e.value)
    logs: list[str] = []
    got = require_focals([bare[0], frames[1]], _aware(tiny_config, default_focal=500.0),
                         logs.append)
    assert [frame_focal(f) for f in got] == [500.0, pytest.approx(KITTI_FOCAL)]
    assert logs == ["note: 1 of 2 frames have no focal length and use "
                    "data.default_focal=500 px"]
    sidecar = tmp_path / "own.png"  # a JSON sidecar beside the image comes before the default
    (tmp_path / "own.json").write_text('{"focal": 640}')
    own = dataclasses.replace(bare[0], image_path=str(sidecar))
    assert frame_focal(require_focals([own], _aware(tiny_config))[0]) == 640.0


def test_json_sidecar(tmp_path):
    image = tmp_path / "frame.png"
    assert read_sidecar_focal(image) is None
    (tmp_path / "frame.json").write_text(json.dumps({"focal": 612.5}))
    assert read_sidecar_focal(image) == 612.5
    for text, needle in (("{not json", "JSON"), ('{"f": 1}', '"focal"'),
                         ('{"focal": "wide"}', "not a number")):
        (tmp_path / "frame.json").write_text(text)
        with pytest.raises(DataFormatError) as e:
            read_sidecar_focal(image)
        assert e.value.path == str(tmp_path / "frame.json") and needle in str(e.value)


def test_predict_focal_sources_and_refusal(tmp_path, scenes):
    from distinajax.inference.media import resolve_focals
    from distinajax.inference.predictor import Predictor

    pred = Predictor.__new__(Predictor)  # the focal logic only: no run restored
    pred.camera_aware = True
    pred.config = config_lib.Config()
    a, b = tmp_path / "a.png", scenes[1.5] / "image_2" / "000000.png"
    (tmp_path / "a.json").write_text('{"focal": 400}')
    assert resolve_focals(pred, [a, b], None) == {a: 400.0, b: pytest.approx(1.5 * KITTI_FOCAL)}
    assert resolve_focals(pred, [a, b], "321") == {a: 321.0, b: 321.0}
    with pytest.raises(DataFormatError, match="--focal"):
        resolve_focals(pred, [a], "zero")
    lone = tmp_path / "lone.png"
    with pytest.raises(ValueError) as e:
        resolve_focals(pred, [lone], None)
    assert str(lone) in str(e.value) and "--focal" in str(e.value) and "lone.json" in str(e.value)
    pred.config = config_lib.replace(pred.config, data={"default_focal": 99.0})
    assert resolve_focals(pred, [lone], None) == {lone: 99.0}
    pred.camera_aware = False
    assert resolve_focals(pred, [lone], None) == {}


# ------------------------------------------------------------------------------- config


def test_config_rules(tiny_config):
    jitter = config_lib.replace(tiny_config, data={"scale_jitter": (0.7, 1.0)})
    with pytest.raises(ConfigError, match="model.camera_aware=true"):
        config_lib.validate_for_training(jitter)
    config_lib.validate_for_training(_aware(jitter))
    with pytest.raises(ConfigError, match="retinanet"):
        config_lib.ModelConfig(variant="retinanet", camera_aware=True)
    aware = _aware(tiny_config)  # a run trained camera-aware restores camera-aware
    assert config_lib.from_dict(json.loads(json.dumps(config_lib.to_dict(aware)))) == aware
    old = config_lib.to_dict(tiny_config)
    del old["model"]["camera_aware"], old["model"]["reference_focal"]  # config.json of before
    assert not config_lib.from_dict(old).model.camera_aware


# ---------------------------------------------------------------------------- generator


def test_generator_camera(scenes, tmp_path, capsys):
    """The same worlds through another focal length: calib P2 follows the camera, distances
    are equal, boxes of fully visible objects scale with the focal about the principal
    point; KITTI's camera writes exactly KITTI's calib."""
    assert (scenes[1.0] / "calib" / "000000.txt").read_text() == syn.calib_text()
    sets = {k: read_kitti(root)[0] for k, root in scenes.items()}
    ratios = {0.6: [], 1.5: []}
    for k in (0.6, 1.5):
        np.testing.assert_allclose(sets[k][0].calib_p2[:, :3],
                                   syn.KITTI_CAMERA.scaled(k).p2[:, :3])
        for f1, fk in zip(sets[1.0], sets[k], strict=True):
            for d, box in zip(f1.distances, f1.boxes, strict=True):
                hit = np.flatnonzero(np.isclose(fk.distances, d))
                # tall, and inside rows that stay in the frame at x1.5 about cy = 173
                if hit.size == 1 and box[3] - box[1] > 30 and box[1] > 60 and box[3] < 300:
                    bk = fk.boxes[hit[0]]
                    ratios[k].append((bk[3] - bk[1]) / (box[3] - box[1]))
    for k, r in ratios.items():
        assert len(r) >= 2 and np.median(r) == pytest.approx(k, rel=0.08), (k, r)
    assert not syn.is_complete(scenes[0.6], 3, seed=16)  # KITTI's camera: another set
    assert syn.is_complete(scenes[0.6], 3, seed=16, camera=syn.KITTI_CAMERA.scaled(0.6))
    small = syn.Camera(focal=300.0, cx=160.0, cy=60.0, height=128, width=320)
    image, labels, _ = syn.render_frame(16, 0, camera=small)
    assert image.shape == (128, 320, 3)
    assert all(0 <= lab.box[0] <= lab.box[2] < 320 and lab.box[3] < 128 for lab in labels)
    assert syn.main(["--out", str(tmp_path / "bad"), "--frames", "1",
                     "--image-size", "12"]) == 2
    assert "--image-size '12'" in capsys.readouterr().err
    with pytest.raises(ValueError, match="principal point"):
        syn.camera_from_args(principal_point="2000,10")
