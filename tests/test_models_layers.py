"""The layers (models/layers.py): symmetric padding of strided convolutions and the three
norm kinds (frozen, batch, group), alone and as the model config sets them."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from model_helpers import KEY, TINY, shapes

from distinajax.config import ModelConfig
from distinajax.models.layers import FrozenBatchNorm, conv, materialize, norm

# ------------------------------------------------------------------ symmetric padding


def numpy_conv(x: np.ndarray, k: np.ndarray, stride: int, pad: tuple[int, int]) -> np.ndarray:
    """NHWC x HWIO cross-correlation, pad = (before, after) on both spatial axes."""
    x = np.pad(x, ((0, 0), pad, pad, (0, 0)))
    kh, kw = k.shape[:2]
    oh = (x.shape[1] - kh) // stride + 1
    ow = (x.shape[2] - kw) // stride + 1
    out = np.zeros((x.shape[0], oh, ow, k.shape[3]))
    for i in range(oh):
        for j in range(ow):
            patch = x[:, i * stride : i * stride + kh, j * stride : j * stride + kw, :]
            out[:, i, j] = np.einsum("bhwc,hwco->bo", patch, k)
    return out


@pytest.mark.parametrize(("kernel", "pad"), [(3, 1), (7, 3)])
def test_stride2_conv_pads_symmetrically(kernel: int, pad: int) -> None:
    rng = np.random.default_rng(16)
    x = rng.normal(size=(1, 8, 10, 3)).astype(np.float32)  # even sizes: SAME is asymmetric
    w = rng.normal(size=(kernel, kernel, 3, 4)).astype(np.float32)
    dn = ("NHWC", "HWIO", "NHWC")

    @jax.jit
    def run(x, w):
        got = conv(4, kernel, 2, bias=False).apply({"params": {"kernel": w}}, x)
        sym = jax.lax.conv_general_dilated(x, w, (2, 2), ((pad, pad), (pad, pad)),
                                           dimension_numbers=dn)
        same = jax.lax.conv_general_dilated(x, w, (2, 2), "SAME", dimension_numbers=dn)
        return got, sym, same

    got, sym, same = (np.asarray(v) for v in run(x, w))
    np.testing.assert_allclose(got, sym, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(got, numpy_conv(x, w, 2, (pad, pad)), rtol=1e-4, atol=1e-4)
    # XLA's SAME pads (pad - 1, pad) here: the same shape, different (shifted) values.
    assert same.shape == got.shape == (1, 4, 5, 4)
    assert np.abs(same - got).max() > 1e-1
    np.testing.assert_allclose(same, numpy_conv(x, w, 2, (pad - 1, pad)), rtol=1e-4, atol=1e-4)


def test_conv_adds_its_bias_in_float32_and_sums_its_gradient_in_float32() -> None:
    """A bfloat16 `conv`: the output is bfloat16, the float32 bias is added unrounded and the
    sum rounded once; the bias gradient is the float32 sum of the bfloat16 cotangent. In
    float32 it is nn.Conv's output exactly."""
    rng = np.random.default_rng(16)
    x = jnp.asarray(rng.normal(size=(2, 6, 7, 3)), jnp.float32)
    w = rng.normal(size=(3, 3, 3, 5)).astype(np.float32)
    b = np.float32(1 / 3) + rng.normal(size=(5,)).astype(np.float32) * np.float32(1e-3)
    params = {"params": {"kernel": jnp.asarray(w), "bias": jnp.asarray(b)}}
    mod = conv(5, 3, dtype=jnp.bfloat16)
    y = mod.apply(params, x.astype(jnp.bfloat16))
    assert y.dtype == jnp.bfloat16
    plain = conv(5, 3, bias=False, dtype=jnp.bfloat16).apply(
        {"params": {"kernel": params["params"]["kernel"]}}, x.astype(jnp.bfloat16))
    want = (plain.astype(jnp.float32) + b).astype(jnp.bfloat16)  # b not rounded first
    np.testing.assert_array_equal(np.asarray(y, np.float32), np.asarray(want, np.float32))
    ct = jnp.asarray(rng.normal(size=y.shape), jnp.bfloat16)
    gb = jax.grad(lambda p: jnp.sum((mod.apply(p, x.astype(jnp.bfloat16)) * ct)
                                    .astype(jnp.float32)))(params)["params"]["bias"]
    assert gb.dtype == jnp.float32
    np.testing.assert_allclose(gb, np.asarray(ct, np.float64).sum(axis=(0, 1, 2)), rtol=1e-5)
    ref = nn.Conv(5, (3, 3), padding=((1, 1), (1, 1))).apply(params, x)
    np.testing.assert_array_equal(conv(5, 3).apply(params, x), ref)


# ---------------------------------------------------------------------------------- norms


class NormNet(nn.Module):
    """conv -> norm: the norm sees non-trivial per-channel statistics."""

    kind: str
    train: bool
    trainable_affine: bool = True

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = conv(8, 3, name="conv")(x)
        return norm(self.kind, self.train, name="bn", trainable_affine=self.trainable_affine,
                    channels=8, groups=4)(x)


def run_norm(kind: str, train: bool, variables, x, trainable_affine: bool = True):
    """Jitted apply; in training also returns the batch_stats it would write back."""
    net = NormNet(kind, train, trainable_affine)
    if not train:
        return jax.jit(net.apply)(variables, x), None
    return jax.jit(lambda v, x: net.apply(v, x, mutable=["batch_stats"]))(variables, x)


def norm_batches():
    """Two batches that share their first sample and differ in the rest."""
    rng = np.random.default_rng(7)
    sample = rng.normal(size=(1, 6, 6, 3))
    a = np.concatenate([sample, 3.0 + rng.normal(size=(1, 6, 6, 3))])
    b = np.concatenate([sample, -2.0 + 4.0 * rng.normal(size=(2, 6, 6, 3))])
    return a.astype(np.float32), b.astype(np.float32)


def conv_out(variables, x) -> np.ndarray:
    """What the norm sees: the conv's output, in numpy."""
    return numpy_conv(x, np.asarray(variables["params"]["conv"]["kernel"]), 1, (1, 1)) + \
        np.asarray(variables["params"]["conv"]["bias"])


def norm_variables(kind: str) -> dict:
    """Generic values (filled by hand, no init compile); BN running stats far from the
    batch statistics, so a norm that used the wrong ones would show."""
    rng = np.random.default_rng(3)
    f = lambda *s: rng.normal(size=s).astype(np.float32)
    variables = {"params": {"conv": {"kernel": 0.3 * f(3, 3, 3, 8), "bias": 0.1 * f(8)},
                            "bn": {"scale": 1 + 0.1 * f(8), "bias": np.full(8, 0.3, np.float32)}}}
    if kind != "group":
        variables["batch_stats"] = {"bn": {"mean": f(8),
                                           "var": rng.uniform(0.5, 2, 8).astype(np.float32)}}
    return variables


@pytest.mark.parametrize("kind", ["frozen", "batch", "group"])
def test_norm_variable_layout_and_init(kind: str) -> None:
    a, _ = norm_batches()
    variables = jax.jit(NormNet(kind, False).init)(KEY, a)
    assert jax.tree.map(np.shape, variables) == jax.tree.map(np.shape, norm_variables(kind))
    # torchvision's starting values: weight 1, bias 0, running mean 0, running var 1.
    np.testing.assert_array_equal(variables["params"]["bn"]["scale"], 1.0)
    np.testing.assert_array_equal(variables["params"]["bn"]["bias"], 0.0)
    if kind != "group":
        np.testing.assert_array_equal(variables["batch_stats"]["bn"]["mean"], 0.0)
        np.testing.assert_array_equal(variables["batch_stats"]["bn"]["var"], 1.0)


def test_frozen_bn_uses_running_averages_in_training() -> None:
    a, b = norm_batches()
    variables = norm_variables("frozen")
    out_a, upd_a = run_norm("frozen", True, variables, a)
    out_b, upd_b = run_norm("frozen", True, variables, b)
    # The shared sample's output does not depend on what else is in the batch ...
    np.testing.assert_allclose(out_a[0], out_b[0], rtol=1e-6, atol=1e-6)
    # ... and the running averages come back exactly as they went in.
    for upd in (upd_a, upd_b):
        jax.tree.map(np.testing.assert_array_equal, upd["batch_stats"],
                     variables["batch_stats"])
    # It is the running-average formula, the same as in eval.
    st, pr = variables["batch_stats"]["bn"], variables["params"]["bn"]
    want = (conv_out(variables, a) - st["mean"]) / np.sqrt(st["var"] + 1e-5) * pr["scale"]
    np.testing.assert_allclose(out_a, want + pr["bias"], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(run_norm("frozen", False, variables, a)[0], out_a,
                               rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("trainable", [False, True])
def test_frozen_bn_affine_gradient(trainable: bool) -> None:
    a, _ = norm_batches()
    variables = norm_variables("frozen")
    net = NormNet("frozen", train=True, trainable_affine=trainable)
    weights = np.random.default_rng(1).normal(size=(2, 6, 6, 8)).astype(np.float32)
    loss = lambda p: jnp.sum(net.apply({**variables, "params": p}, a) * weights)
    grads = jax.jit(jax.grad(loss))(variables["params"])
    assert np.abs(grads["conv"]["kernel"]).max() > 0  # the gradient itself flows through
    for name in ("scale", "bias"):
        g = np.abs(grads["bn"][name])
        assert (g.max() > 0) if trainable else np.all(g == 0), name


@pytest.mark.parametrize("trainable", [False, True])
@pytest.mark.parametrize("depth", [18, 50])
def test_model_config_reaches_every_frozen_norm(depth: int, trainable: bool) -> None:
    """ModelConfig(norm="frozen", train_norm_affine=...) reaches every backbone norm (bn1,
    each block's bns and downsample_1); recorded while tracing, without computing."""
    seen: list[tuple[str, bool]] = []

    def record(next_fun, args, kwargs, context):
        if isinstance(context.module, FrozenBatchNorm) and context.method_name == "__call__":
            seen.append(("/".join(context.module.path), context.module.trainable))
        return next_fun(*args, **kwargs)

    config = ModelConfig(**dict(TINY, depth=depth), norm="frozen", train_norm_affine=trainable)
    with nn.intercept_methods(record):
        _, variables = shapes(config, batch=1)
    # ResNet-18: bn1 + 8 blocks x 2 + 3 downsamples; ResNet-50: bn1 + 16 x 3 + 4.
    assert len(seen) == {18: 20, 50: 53}[depth]
    assert all(t == trainable for _, t in seen)
    names = {n for n, _ in seen}
    assert {"backbone/bn1", "backbone/layer2_0/downsample_1"} <= names
    assert all(n.startswith("backbone/") for n in names)
    # Frozen norms keep torchvision's running-average slots.
    assert set(variables["batch_stats"]["backbone"]["bn1"]) == {"mean", "var"}


def test_batch_norm_uses_batch_stats_in_training_running_in_eval() -> None:
    a, b = norm_batches()
    variables = norm_variables("batch")
    out_a, upd_a = run_norm("batch", True, variables, a)
    out_b, _ = run_norm("batch", True, variables, b)
    # Training: the shared sample is normalised with its batch's statistics.
    assert np.abs(np.asarray(out_a[0] - out_b[0])).max() > 1e-1
    y = conv_out(variables, a)
    mu, var = y.mean((0, 1, 2)), y.var((0, 1, 2))
    pr, old = variables["params"]["bn"], variables["batch_stats"]["bn"]
    np.testing.assert_allclose(out_a, (y - mu) / np.sqrt(var + 1e-5) * pr["scale"] + pr["bias"],
                               rtol=1e-4, atol=1e-4)
    # The running averages move: momentum 0.9 on the old value (PyTorch's 0.1 on the new).
    new = upd_a["batch_stats"]["bn"]
    np.testing.assert_allclose(new["mean"], 0.9 * old["mean"] + 0.1 * mu, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(new["var"], 0.9 * old["var"] + 0.1 * var, rtol=1e-4, atol=1e-5)
    # Eval: running averages, so the sample's output no longer depends on the batch.
    moved = {**variables, **upd_a}
    ea, _ = run_norm("batch", False, moved, a)
    eb, _ = run_norm("batch", False, moved, b)
    np.testing.assert_allclose(ea[0], eb[0], rtol=1e-6, atol=1e-6)
    want = (y - new["mean"]) / np.sqrt(new["var"] + 1e-5) * pr["scale"] + pr["bias"]
    np.testing.assert_allclose(ea, want, rtol=1e-4, atol=1e-4)


def test_group_norm_has_no_batch_stats() -> None:
    a, b = norm_batches()
    variables = norm_variables("group")
    out_a, upd = run_norm("group", True, variables, a)
    out_b, _ = run_norm("group", True, variables, b)
    assert upd == {}  # nothing to write back
    np.testing.assert_allclose(out_a[0], out_b[0], rtol=1e-5, atol=1e-5)  # per sample
    # Four groups of two channels: each normalised to mean 0 before scale / bias.
    pr = variables["params"]["bn"]
    z = (np.asarray(out_a) - pr["bias"]) / pr["scale"]
    np.testing.assert_allclose(z.reshape(2, -1, 4, 2).mean(axis=(1, 3)), 0.0, atol=1e-4)
    # Whole model: no BatchNorm anywhere, the bottleneck head follows the backbone.
    _, model_vars = shapes(ModelConfig(**TINY, norm="group"), batch=1)
    assert "batch_stats" not in model_vars
    assert "scale" in model_vars["params"]["distance"]["bn1"]


# ------------------------------------------------------------------ materialize


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_materialize_is_the_identity_and_so_is_its_gradient(dtype) -> None:
    x = jnp.asarray(np.r_[np.random.default_rng(16).standard_normal(61) * 1e3,
                          0.0, -0.0, 1e-30], dtype)
    y = jax.jit(materialize)(x)
    assert y.dtype == x.dtype
    np.testing.assert_array_equal(np.asarray(y, np.float32), np.asarray(x, np.float32))
    assert np.signbit(np.asarray(y, np.float32)[62])  # -0.0 stays -0.0
    c = jnp.arange(x.size, dtype=jnp.float32)
    g = jax.grad(lambda v: jnp.sum(materialize(v).astype(jnp.float32) * c))(x)
    want = np.asarray(c.astype(dtype), np.float32)
    np.testing.assert_array_equal(np.asarray(g, np.float32), want)
    # the derivative is the identity's, not the division's (NaN at inf)
    assert float(jax.grad(lambda v: materialize(v))(jnp.asarray(np.inf, dtype))) == 1.0


def _fusions_computing(hlo: str, op: str) -> int:
    """How many fused computations of an optimised HLO text contain `op` instructions."""
    comps = hlo.split("\n\n")
    return sum(1 for c in comps if c.lstrip().startswith("%fused") and f" {op}(" in c)


def test_materialize_computes_a_residual_chain_once() -> None:
    """Without it XLA's CPU compiler computes relu(a + relu(b + relu(c))) inside every
    consumer (here: a sum and a transposing copy); with it, in one fusion that both read."""
    if jax.default_backend() != "cpu":
        pytest.skip("materialize acts on the CPU backend only")

    def f(a, b, c, barrier):
        x = jax.nn.relu(a + jax.nn.relu(b + jax.nn.relu(c)))
        x = materialize(x) if barrier else x
        return x.sum(axis=1), jnp.transpose(x) * 2.0

    args = [jnp.ones((64, 128)) * v for v in (1.0, -2.0, 3.0)]
    hlo = {b: jax.jit(f, static_argnums=3).lower(*args, b).compile().as_text()
           for b in (False, True)}
    assert _fusions_computing(hlo[False], "maximum") >= 2, (
        "XLA no longer copies the chain into each consumer: materialize may be dropped")
    assert _fusions_computing(hlo[True], "maximum") == 1, hlo[True]
    for got, want in zip(jax.jit(f, static_argnums=3)(*args, True), f(*args, False),
                         strict=True):
        np.testing.assert_array_equal(got, want)
