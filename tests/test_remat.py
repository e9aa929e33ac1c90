"""model.remat: the same parameters, outputs, gradients and batch statistics with remat
(both parts, "all"); the recomputation is really in the program for every choice; bad
values refused."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from distinajax.config import REMATS, ConfigError, ModelConfig
from distinajax.models import build_model

# BatchNorm in the backbone and in the bottleneck distance head: remat has to carry the
# `train` flag and the batch_stats update through the recomputed blocks.
CFG = ModelConfig(depth=18, norm="batch", distance_head="bottleneck", fpn_channels=16,
                  head_channels=16, head_convs=1, levels=(3, 4))
FAST = {"xla_backend_optimization_level": 0}  # compile time is most of the test


def _run(cfg: ModelConfig, x: jax.Array):
    model = build_model(cfg)
    key = jax.random.key(0)
    variables = jax.jit(lambda k: model.init(k, x, train=False)).lower(key).compile(
        compiler_options=FAST)(key)

    def loss(params):
        out, upd = model.apply({**variables, "params": params}, x, train=True,
                               mutable=["batch_stats"])
        return sum(jnp.sum(jnp.sin(v)) for v in out.values()), upd

    step = jax.jit(jax.value_and_grad(loss, has_aux=True))
    (value, upd), grads = step.lower(variables["params"]).compile(
        compiler_options=FAST)(variables["params"])
    jaxpr = str(jax.make_jaxpr(loss)(variables["params"]))
    return variables, value, upd, grads, jaxpr


@pytest.mark.slow
def test_every_remat_choice_same_numbers():
    x = jnp.asarray(np.random.default_rng(0).normal(size=(2, 32, 64, 3)), jnp.float32)
    ref_vars, ref_value, ref_upd, ref_grads, ref_jaxpr = _run(CFG, x)
    assert "remat" not in ref_jaxpr and "checkpoint" not in ref_jaxpr
    # "all" runs both code paths (backbone blocks and heads); "backbone" and "heads" are its
    # halves, checked for their jaxpr only (a compile each would double the test's time).
    for choice in REMATS[1:3]:
        cfg = dataclasses.replace(CFG, remat=choice)
        model = build_model(cfg)
        params = jax.eval_shape(lambda k, m=model: m.init(k, x, train=False),
                                jax.random.key(0))["params"]
        jaxpr = str(jax.make_jaxpr(lambda p, m=model: m.apply(
            {"params": p, "batch_stats": ref_upd["batch_stats"]}, x, train=True,
            mutable=["batch_stats"]))(params))
        assert "checkpoint" in jaxpr or "remat" in jaxpr, choice
    for choice in ("all",):
        variables, value, upd, grads, jaxpr = _run(dataclasses.replace(CFG, remat=choice), x)
        assert "checkpoint" in jaxpr or "remat" in jaxpr, choice
        assert jax.tree.structure(variables) == jax.tree.structure(ref_vars)
        for a, b in zip(jax.tree.leaves(variables), jax.tree.leaves(ref_vars), strict=True):
            np.testing.assert_array_equal(a, b)  # same names, same rng order
        np.testing.assert_allclose(value, ref_value, rtol=1e-6)
        for a, b in zip(jax.tree.leaves((upd, grads)), jax.tree.leaves((ref_upd, ref_grads)),
                        strict=True):
            scale = max(float(np.max(np.abs(b))), 1e-30)
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5 * scale)


def test_remat_value_checked():
    with pytest.raises(ConfigError, match="remat"):
        ModelConfig(remat="blocks")
