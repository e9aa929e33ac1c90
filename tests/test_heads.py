"""The heads (models/heads.py): constant outputs at init, the flatten order, and the
distance uncertainty's sibling output (model.distance_uncertainty; "none" unchanged)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax.traverse_util import flatten_dict
from model_helpers import KEY
from model_helpers import SIGMA_TINY as TINY
from model_helpers import init_and_apply as _init

from distinajax.config import ConfigError, ModelConfig
from distinajax.models.heads import ClassificationHead, RegressionHead


def test_head_outputs_at_init() -> None:
    """The heads alone on a small map: constant outputs, bboxext's fifth value = bias."""
    x = jax.random.normal(KEY, (1, 4, 5, 8))
    cls = ClassificationHead(9, 3, channels=8, depth=1)
    reg = RegressionHead(9, 5, channels=8, depth=1, distance_bias_init=20.0)

    @jax.jit  # one small compile instead of many eager ops
    def run(k, x):
        return cls.init_with_output(k, x)[0], reg.init_with_output(k, x)

    logits, (out, variables) = run(KEY, x)
    assert logits.shape == (1, 4 * 5 * 9, 3)
    np.testing.assert_allclose(logits, -math.log(99), rtol=1e-6)
    assert out.shape == (1, 4 * 5 * 9, 5)
    np.testing.assert_allclose(out[..., :4], 0.0)
    np.testing.assert_allclose(out[..., 4], 20.0)
    assert variables["params"]["output"]["kernel"].shape == (3, 3, 8, 45)


def test_head_flatten_order_is_position_then_anchor() -> None:
    """[B, H, W, A * K] -> [B, H * W * A, K]: row-major positions, then the A anchors, the
    order AnchorGenerator lays its boxes out in."""
    h, w, a, k = 3, 4, 9, 2
    x = jax.random.normal(KEY, (1, h, w, 8))
    cls = ClassificationHead(a, k, channels=8, depth=1)

    @jax.jit
    def run(x):
        variables = cls.init(KEY, x)
        # A non-zero output kernel, so that every output differs.
        variables = jax.tree_util.tree_map_with_path(
            lambda path, v: jax.random.normal(KEY, v.shape) if "output" in str(path) else v,
            variables,
        )
        out, inter = cls.apply(variables, x, capture_intermediates=True)
        return out, inter["intermediates"]["output"]["__call__"][0]

    out, raw = run(x)
    out, raw = np.asarray(out), np.asarray(raw)
    assert raw.shape == (1, h, w, a * k)
    for y, xx, anchor, c in [(0, 1, 0, 0), (1, 0, 3, 1), (2, 3, 8, 1)]:
        assert out[0, (y * w + xx) * a + anchor, c] == raw[0, y, xx, anchor * k + c]


# ---------------------------------------------------------------------- distance uncertainty


def test_none_unchanged_and_laplace_adds_only_the_sibling(tiny_models):
    (plain, out_plain), (unc, out_unc) = tiny_models["none"], tiny_models["laplace"]
    fp, fu = flatten_dict(plain["params"]), flatten_dict(unc["params"])
    assert not any("log_scale" in k for k in fp)
    extra = set(fu) - set(fp)
    assert extra == {("distance", "head", "log_scale", "kernel"),
                     ("distance", "head", "log_scale", "bias")}
    for k, v in fp.items():  # every shared parameter bit-identical (flax folds in names)
        np.testing.assert_array_equal(np.asarray(v), np.asarray(fu[k]), err_msg=str(k))
    assert set(out_plain) == {"cls_logits", "box_deltas", "distance"}
    for k in out_plain:
        np.testing.assert_array_equal(np.asarray(out_plain[k]), np.asarray(out_unc[k]))
    s = out_unc["distance_log_scale"]
    assert s.shape == out_unc["distance"].shape and s.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(s), math.log(3.0), rtol=1e-6)  # sigma_init 3 m


def test_bboxext_sixth_channel_and_retinanet_refused():
    cfg = ModelConfig(**TINY, variant="bboxext", distance_uncertainty="gaussian",
                      distance_sigma_init=5.0)
    variables, out = _init(cfg)
    a = 9
    assert variables["params"]["regression"]["output"]["bias"].shape == (6 * a,)
    np.testing.assert_allclose(np.asarray(out["distance_log_scale"]), math.log(5.0), rtol=1e-6)
    with pytest.raises(ConfigError, match="variant=retinanet"):
        ModelConfig(variant="retinanet", distance_uncertainty="laplace")
    with pytest.raises(ConfigError, match="distance_uncertainty='student'"):
        ModelConfig(distance_uncertainty="student")
    with pytest.raises(ConfigError, match="distance_sigma_init"):
        ModelConfig(distance_sigma_init=0.0)


def test_distance_output_scale_starts_at_the_bias_and_scales_the_output_s_steps() -> None:
    """model.distance_output_scale: the same parameters (shapes and kernel), the same start
    (bias_init), and the output's dependence on the kernel `scale` times the paper's, so an
    Adam step of the same size moves the distance `scale` times as far."""
    from distinajax.models.heads import make_distance_head

    x = jax.random.normal(KEY, (1, 4, 5, 8))
    plain = make_distance_head("base", 9, channels=8, bias_init=20.0)
    scaled = make_distance_head("base", 9, channels=8, bias_init=20.0, output_scale=10.0)

    @jax.jit
    def run(k, x):
        return plain.init_with_output(k, x), scaled.init_with_output(k, x)

    (d1, v1), (d10, v10) = run(KEY, x)
    shapes = jax.tree_util.tree_map(jnp.shape, v1)
    assert jax.tree_util.tree_map(jnp.shape, v10) == shapes  # a paper checkpoint loads
    k1, k10 = v1["params"]["head"]["output"]["kernel"], v10["params"]["head"]["output"]["kernel"]
    np.testing.assert_array_equal(k1, k10)
    assert float(jnp.std(d1)) > 0  # the kernel's normal(0.01) start moves the output a little
    np.testing.assert_allclose(d10 - 20.0, 10.0 * (d1 - 20.0), rtol=1e-4, atol=1e-5)
    with pytest.raises(ConfigError, match="distance_output_scale"):
        ModelConfig(variant="bboxext", distance_output_scale=10.0)
