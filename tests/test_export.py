"""jax.export of the whole inference (forward, decode, device NMS): the same detections as the
model path and the host NMS, symbolic batch, cpu and cuda lowered, the format checked, the
focal length as an input of a camera-aware model and the sigmas of distance uncertainty."""

from __future__ import annotations

import json
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from model_helpers import CANVAS
from model_helpers import SIGMA_TINY as TINY

from distinajax import config as config_lib
from distinajax.interop.export import export_inference, load_exported, make_inference_fn
from distinajax.interop.torch_import import model_variables
from distinajax.runs.folder import save_converted

pytest.importorskip("flatbuffers", reason="jax.export serialisation needs flatbuffers")


def _config() -> config_lib.Config:
    # Two levels, one head conv, narrow: the export machinery, not the model, is under test.
    return config_lib.Config(
        model=config_lib.ModelConfig(depth=18, norm="frozen", levels=(3, 4), fpn_channels=16,
                                     head_channels=16, head_convs=1, num_classes=3,
                                     distance_head="base"),
        data=config_lib.DataConfig(canvas=(64, 64), classes=("a", "b", "c")),
        # Score threshold 0: random weights score near 0.5 or anywhere, and NMS must have
        # candidates; D = 20 < T = 50, so the NMS truncates.
        eval=config_lib.EvalConfig(pre_nms_topk=50, max_detections=20, score_threshold=0.0),
    )


def _variables(cfg, seed=0):
    """The model's own random init, with the zero-initialised output convolutions of the
    classification and box heads drawn at random too: scores spread over (0, 1) and boxes
    move off the anchors, so NMS keeps some candidates and suppresses others."""
    rng = np.random.default_rng(seed)
    variables = jax.device_get(model_variables(cfg, jax.random.key(seed)))
    for head, std in (("classification", 0.3), ("regression", 0.1)):
        out = variables["params"][head]["output"]
        out["kernel"] = rng.normal(0, std, out["kernel"].shape).astype(np.float32)
        out["bias"] = rng.normal(0, 0.5, out["bias"].shape).astype(np.float32)
    return variables


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    cfg = _config()
    variables = _variables(cfg)
    path = export_inference(variables, cfg, tmp_path_factory.mktemp("exp") / "m.jaxexport")
    images = np.random.default_rng(1).normal(size=(2, 64, 64, 3)).astype(np.float32)
    return cfg, variables, path, load_exported(path), images


def test_exported_matches_model_path(exported):
    cfg, variables, path, model, images = exported
    assert path.name == "m.jaxexport"
    ref = jax.device_get(jax.jit(make_inference_fn(cfg))(variables, images))
    out2 = jax.device_get(model(images))
    out1 = jax.device_get(model(images[:1]))  # the same export, another batch size
    assert set(out2) == {"boxes", "scores", "labels", "distances", "levels", "valid"}
    for k in out2:
        assert out2[k].shape[0] == 2 and out1[k].shape[0] == 1
        assert out2[k].shape[1] == 20
        np.testing.assert_allclose(out2[k], ref[k], rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(out1[k], ref[k][:1], rtol=1e-5, atol=1e-5)
    assert out2["labels"].dtype == np.int32 and out2["valid"].dtype == bool
    assert out2["valid"].all()  # 50 candidates at threshold 0: 20 kept per image
    assert set(np.unique(out2["levels"])) <= {3, 4}


def test_a_model_of_product_convolutions_exports_with_its_symbolic_batch(exported, tmp_path):
    """conv_impl=auto (the paper presets') plans each convolution from its shape; the
    export's batch is symbolic, planned as batch 1. Before, the export failed on it."""
    cfg, variables, _, _, images = exported
    auto = config_lib.replace(cfg, model={"conv_impl": "auto"})
    model = load_exported(export_inference(variables, auto, tmp_path / "auto.jaxexport",
                                           platforms=("cpu",)))
    ref = jax.device_get(jax.jit(make_inference_fn(cfg))(variables, images))
    for got in (jax.device_get(model(images)), jax.device_get(model(images[:1]))):
        n = got["boxes"].shape[0]
        for k in got:
            np.testing.assert_allclose(got[k], ref[k][:n], rtol=1e-4, atol=1e-4)


def test_loaded_export_compiles_as_predict_does(exported):
    """The loader's jit carries predict's CPU compile options (XLA's own kernels there)."""
    from distinajax import xla_options

    _, _, _, model, images = exported
    if jax.default_backend() != "cpu" or not xla_options.ynn_option_supported():
        pytest.skip("a CPU compiler option this jaxlib lacks")
    text = model._call.lower(model.variables, jnp.asarray(images)).compile().as_text()
    assert '"__ynn_fusion"' not in text
    plain = jax.jit(model.exported.call).lower(model.variables, jnp.asarray(images))
    assert '"__ynn_fusion"' in plain.compile().as_text()  # what the option takes away


def test_export_metadata_and_checks(exported):
    cfg, _, _, model, images = exported
    assert model.platforms == ("cpu", "cuda")
    assert model.canvas == (64, 64) and model.class_names == ["a", "b", "c"]
    assert model.config == cfg
    batch_dim = model.exported.in_avals[-1].shape[0]
    assert jax.export.is_symbolic_dim(batch_dim)
    assert model.meta["outputs"]["boxes"] == "float32[b,20,4]"
    assert model.meta["outputs"]["valid"] == "bool[b,20]"
    assert model.meta["format"] == "distinajax.jaxexport/2"
    assert model.meta["nms"]["max_detections"] == 20
    with pytest.raises(ValueError, match=r"\[B, 64, 64, 3\]"):
        model(images[:, :32])


def test_exported_detections_equal_the_host_nms_path(exported):
    """The reloaded artifact (device NMS inside) gives the detections of the Python path
    with the OpenCV host NMS: forward, decode, `to_detections` at the same thresholds."""
    from distinajax.anchors import AnchorGenerator
    from distinajax.decode import make_decode_fn
    from distinajax.inference.postprocess import to_detections
    from distinajax.models import build_model

    cfg, variables, _, model, images = exported
    ec = cfg.eval
    anchors = AnchorGenerator.from_config(cfg.anchors, cfg.model.levels)(cfg.data.canvas)
    decode = make_decode_fn(anchors.boxes, anchors.levels, cfg.data.canvas,
                            pre_nms_topk=ec.pre_nms_topk)
    net = build_model(cfg.model, cfg.anchors.num_anchors)
    forward = jax.jit(lambda v, x: net.apply(v, x, train=False))
    decoded = jax.device_get(decode(forward(variables, images)))
    scales, sizes = np.array([1.0, 0.5]), np.array([[64, 64], [128, 100]])
    host = to_detections(decoded, scales, sizes, score_threshold=ec.score_threshold,
                         iou_threshold=ec.nms_iou, max_detections=ec.max_detections)
    device = to_detections(jax.device_get(model(images)), scales, sizes)
    for h, d in zip(host, device, strict=True):
        assert len(h) == len(d) == ec.max_detections
        np.testing.assert_array_equal(d.labels, h.labels)
        np.testing.assert_array_equal(d.levels, h.levels)
        np.testing.assert_allclose(d.scores, h.scores, rtol=1e-6)
        np.testing.assert_allclose(d.boxes, h.boxes, rtol=1e-5, atol=1e-4)
        np.testing.assert_allclose(d.distances, h.distances, rtol=1e-5, atol=1e-5)


def test_cuda_lowering_carries_the_nms(exported):
    """The cuda half of the artifact lowers here without a GPU and holds the NMS loop."""
    _, _, _, model, _ = exported
    assert "cuda" in model.exported.platforms
    assert "stablehlo.while" in model.exported.mlir_module()


def test_old_format_is_a_clear_one_line_error(exported, tmp_path):
    """A /1 file (no NMS inside) is refused in one line that says how to re-export."""
    import json

    _, _, path, _, _ = exported
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(arrays["__meta__"].tobytes().decode())
    for fmt, expect in (("distinajax.jaxexport/1", "no longer read; re-export"),
                        ("something/9", "unknown export format")):
        meta["format"] = fmt
        arrays["__meta__"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
        old = tmp_path / f"{fmt.replace('/', '_')}.jaxexport"
        with open(old, "wb") as f:
            np.savez(f, **arrays)
        with pytest.raises(ValueError, match=expect) as e:
            load_exported(old)
        assert str(old) in str(e.value) and "\n" not in str(e.value)


def test_cli_export_from_run_folder(exported, tmp_path, monkeypatch):
    from distinajax.commands import convert
    from distinajax.interop import export as export_mod

    cfg, variables, _, model, images = exported
    run = save_converted(tmp_path / "run", variables, cfg)
    out = tmp_path / "cpu.jaxexport"
    logs: list[str] = []
    assert convert.export_main(["--workdir", str(run), "--out", str(out), "--platforms",
                                "cpu"], log=logs.append) == 0
    assert "step 0" in logs[0]
    cpu_only = load_exported(out)
    assert cpu_only.platforms == ("cpu",)
    np.testing.assert_allclose(jax.device_get(cpu_only(images[:1]))["scores"],
                               jax.device_get(model(images[:1]))["scores"], rtol=1e-5)
    monkeypatch.setattr(export_mod.jax, "default_backend", lambda: "gpu")
    with pytest.raises(RuntimeError, match="re-export"):
        load_exported(out)
    assert convert.main(["export", "--workdir", str(tmp_path / "nope"), "--out",
                         str(out)]) == 2


def test_unknown_export_platform_is_a_clear_error(exported, tmp_path, capsys):
    """`--platforms foo`: one line naming the valid platforms, before any work; the library
    call refuses it the same way."""
    from distinajax.commands import convert
    from distinajax.interop.export import PLATFORMS, export_inference

    cfg, variables, _, _, _ = exported
    out = tmp_path / "x.jaxexport"
    for bad in ("foo", "cpu,foo", ","):
        assert convert.main(["export", "--workdir", str(tmp_path / "any"), "--out", str(out),
                             "--platforms", bad]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and all(p in err for p in PLATFORMS), err
    with pytest.raises(ValueError, match="valid: cpu, cuda, rocm, tpu"):
        export_inference(variables, cfg, out, platforms=("foo",))
    assert not out.exists()


# -------------------------------------------------------------------------- camera-aware


def _export_config(camera_aware: bool) -> config_lib.Config:
    return config_lib.Config(
        model=config_lib.ModelConfig(depth=18, norm="group", group_norm_groups=4, levels=(3, 4),
                                     fpn_channels=8, head_channels=8, head_convs=1,
                                     num_classes=1, distance_head="base",
                                     distance_bias_init=10.0, camera_aware=camera_aware),
        data=config_lib.DataConfig(canvas=(64, 64), classes=("a",), min_side=64, max_side=64),
        eval=config_lib.EvalConfig(pre_nms_topk=20, max_detections=5, score_threshold=0.0))


def test_export_takes_the_focal_as_an_input(tmp_path):
    pytest.importorskip("flatbuffers")
    from distinajax.interop.export import ExportedInference, export_inference, load_exported
    from distinajax.interop.torch_import import model_variables

    cfg = _export_config(True)
    variables = jax.device_get(model_variables(cfg, jax.random.key(0)))
    path = export_inference(variables, cfg, tmp_path / "aware.jaxexport", platforms=("cpu",))
    model = load_exported(path)
    assert model.meta["camera_aware"] and model.meta["reference_focal"] > 0
    images = np.zeros((2, 64, 64, 3), np.float32)
    ref = model.meta["reference_focal"]
    out = jax.device_get(model(images, focal=[ref, 2 * ref]))
    order0, order1 = np.argsort(out["scores"][0]), np.argsort(out["scores"][1])
    np.testing.assert_allclose(out["distances"][1][order1], 2 * out["distances"][0][order0],
                               rtol=1e-5)
    with pytest.raises(ValueError, match="camera-aware"):
        model(images)
    plain = ExportedInference(types.SimpleNamespace(platforms=("cpu",), call=lambda v, x: x),
                              {}, {"canvas": [64, 64]})
    assert not plain.camera_aware and "camera_aware" not in plain.meta
    with pytest.raises(ValueError, match="not camera-aware"):
        plain(images, focal=[1.0, 1.0])


# ---------------------------------------------------------------------- distance uncertainty


def test_export_carries_sigmas(tmp_path, tiny_models):
    from distinajax.interop.export import export_inference

    cfg = config_lib.replace(config_lib.load_preset("tiny"), model={
        **TINY, "distance_uncertainty": "laplace"}, data={"canvas": CANVAS})
    variables, _ = tiny_models["laplace"]
    path = export_inference(variables, cfg, tmp_path / "m.jaxexport", platforms=("cpu",))
    with np.load(path) as z:
        meta = json.loads(z["__meta__"].tobytes().decode())
    assert set(meta["outputs"]) == {"boxes", "scores", "labels", "distances", "levels",
                                    "valid", "sigmas"}
    assert meta["outputs"]["sigmas"].endswith(f"[b,{cfg.eval.max_detections}]")
