"""jax.export of the inference function: same outputs as the model path, symbolic batch."""

from __future__ import annotations

import jax
import numpy as np
import pytest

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
        eval=config_lib.EvalConfig(pre_nms_topk=50),
    )


def _variables(cfg, seed=0):
    rng = np.random.default_rng(seed)

    def one(path, s):
        if path[-1].key == "var":
            return rng.uniform(0.5, 1.5, s.shape).astype(np.float32)
        return rng.normal(0, 0.3, s.shape).astype(np.float32)

    return jax.tree_util.tree_map_with_path(one, model_variables(cfg, abstract=True))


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
    assert set(out2) == {"boxes", "scores", "labels", "distances", "levels"}
    for k in out2:
        assert out2[k].shape[0] == 2 and out1[k].shape[0] == 1
        assert out2[k].shape[1] == 50
        np.testing.assert_allclose(out2[k], ref[k], rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(out1[k], ref[k][:1], rtol=1e-5, atol=1e-5)
    assert out2["labels"].dtype == np.int32
    assert set(np.unique(out2["levels"])) <= {3, 4}


def test_export_metadata_and_checks(exported):
    cfg, _, _, model, images = exported
    assert model.platforms == ("cpu", "cuda")
    assert model.canvas == (64, 64) and model.class_names == ["a", "b", "c"]
    assert model.config == cfg
    batch_dim = model.exported.in_avals[-1].shape[0]
    assert jax.export.is_symbolic_dim(batch_dim)
    assert model.meta["outputs"]["boxes"] == "float32[b,50,4]"
    with pytest.raises(ValueError, match=r"\[B, 64, 64, 3\]"):
        model(images[:, :32])


def test_host_nms_after_export(exported):
    from distinajax.evaluation.postprocess import to_detections

    _, _, _, model, images = exported
    decoded = jax.device_get(model(images))
    dets = to_detections(decoded, np.ones(2), np.full((2, 2), 64), score_threshold=0.0,
                         max_detections=10)
    assert len(dets) == 2 and all(0 < len(d) <= 10 for d in dets)


def test_cli_export_from_run_folder(exported, tmp_path, monkeypatch):
    from distinajax import convert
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
    from distinajax import convert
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
