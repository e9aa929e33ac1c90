"""Losses against values worked by hand, with the formula written out beside each one (also
the NLLs of distance uncertainty)."""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from distinajax import config as config_lib
from distinajax import losses
from distinajax.config import ConfigError, LossConfig
from distinajax.losses import (
    DISTANCE_LOSSES,
    LOG_SCALE_MAX,
    LOG_SCALE_MIN,
    detection_loss,
    focal_loss,
    gaussian_nll,
    huber_loss,
    l1_loss,
    l2_loss,
    laplace_nll,
    log_cosh_loss,
    make_detection_loss,
    resolve_distance_loss,
    smooth_l1_loss,
)
from distinajax.matching import Matcher, assign_targets

# Jitted once per static choice: eager dispatch of the loss's many small ops is slower.
jit_loss = jax.jit(
    detection_loss, static_argnames=("distance_loss", "distance_weight", "focal_alpha",
                                     "focal_gamma", "box_beta")
)


def ev(fn, pred: float, target: float = 0.0, **kw) -> float:
    return float(fn(jnp.float32(pred), jnp.float32(target), **kw))


# ------------------------------------------------------------------------- distance losses


def test_huber_delta_half() -> None:
    # 0.5 e^2 for |e| <= delta, else delta * (|e| - 0.5 delta).
    assert ev(huber_loss, 0.3, delta=0.5) == pytest.approx(0.5 * 0.3**2)  # 0.045
    assert ev(huber_loss, 2.0, delta=0.5) == pytest.approx(0.5 * (2 - 0.25))  # 0.875
    assert ev(huber_loss, 1.0, 3.0, delta=0.5) == pytest.approx(0.875)  # symmetric in e
    assert ev(huber_loss, 0.5, delta=0.5) == pytest.approx(0.125)  # both branches meet
    assert ev(huber_loss, 2.0) == pytest.approx(0.875)  # the default delta is 0.5


def test_smooth_l1_both_sides_of_beta() -> None:
    # 0.5 e^2 / beta for |e| < beta, else |e| - 0.5 beta.
    assert ev(smooth_l1_loss, 0.5, beta=1.0) == pytest.approx(0.5 * 0.25)
    assert ev(smooth_l1_loss, -3.0, beta=1.0) == pytest.approx(3 - 0.5)
    assert ev(smooth_l1_loss, 0.05, beta=1 / 9) == pytest.approx(0.5 * 0.05**2 * 9)
    assert ev(smooth_l1_loss, 1.0, beta=1 / 9) == pytest.approx(1 - 0.5 / 9)


def test_l2_l1_logcosh() -> None:
    p, t = jnp.array([1.0, -2.0, 3.5]), jnp.array([0.0, 1.0, 3.0])
    np.testing.assert_allclose(l2_loss(p, t), [1.0, 9.0, 0.25])  # (p - t)^2, as MSELoss
    np.testing.assert_allclose(l2_loss(p, t), 2 * optax.l2_loss(p, t))
    np.testing.assert_allclose(l1_loss(p, t), [1.0, 3.0, 0.5])
    assert ev(log_cosh_loss, 1.0) == pytest.approx(math.log(math.cosh(1.0)), rel=1e-6)
    for e in (1000.0, -1000.0):  # cosh(1000) overflows; the loss must not
        v = ev(log_cosh_loss, e)
        assert math.isfinite(v) and v == pytest.approx(1000 - math.log(2), rel=1e-6)


@pytest.mark.parametrize("name", sorted(DISTANCE_LOSSES))
def test_distance_loss_gradients_finite_at_extremes(name: str) -> None:
    fn = resolve_distance_loss(name)
    pred = jnp.array([1e4, -1e4, 0.0, 1.0, 3.0])
    target = jnp.array([0.0, 1e4, 1e4, 1.0, 3.0])
    g = jax.grad(lambda p: jnp.sum(fn(p, target)))(pred)
    assert np.all(np.isfinite(g))
    assert np.all(np.isfinite(fn(pred, target)))
    # Zero error: zero slope (l1 takes the subgradient +1 there, as jnp.abs does).
    assert np.all(np.abs(g[3:]) <= (1.0 if name == "l1" else 0.0))


# ------------------------------------------------------------------------------ focal loss


def hand_focal(x: float, y: int, alpha: float = 0.25, gamma: float = 2.0) -> float:
    """-alpha_t (1 - p_t)^gamma log(p_t), p_t = p for y = 1 and 1 - p for y = 0."""
    p = 1 / (1 + math.exp(-x))
    p_t = p if y == 1 else 1 - p
    alpha_t = alpha if y == 1 else 1 - alpha
    return -alpha_t * (1 - p_t) ** gamma * math.log(p_t)


@pytest.mark.parametrize("x", [0.0, 2.0, -2.0])
@pytest.mark.parametrize("y", [0, 1])
def test_focal_loss_by_hand(x: float, y: int) -> None:
    got = float(focal_loss(jnp.float32(x), jnp.float32(y), alpha=0.25, gamma=2.0))
    assert got == pytest.approx(hand_focal(x, y), rel=1e-5)


def test_focal_loss_known_numbers() -> None:
    # Logit 0: p = 0.5, so 0.25 * 0.25 * log 2 (positive) and 0.75 * 0.25 * log 2 (negative).
    got = focal_loss(jnp.zeros(2), jnp.array([1.0, 0.0]))
    np.testing.assert_allclose(got, [0.0625 * math.log(2), 0.1875 * math.log(2)], rtol=1e-6)
    # Logits +-100: finite loss and gradient (saturated sigmoid).
    x = jnp.array([100.0, -100.0, 100.0, -100.0])
    y = jnp.array([1.0, 1.0, 0.0, 0.0])
    assert np.all(np.isfinite(focal_loss(x, y)))
    assert np.all(np.isfinite(jax.jit(jax.grad(lambda v: jnp.sum(focal_loss(v, y))))(x)))


# ------------------------------------------------------------------- the combined loss


def np_smooth_l1(e: np.ndarray, beta: float) -> np.ndarray:
    a = np.abs(e)
    return np.where(a < beta, 0.5 * e**2 / beta, a - 0.5 * beta)


def np_huber(e: np.ndarray, delta: float = 0.5) -> np.ndarray:
    a = np.abs(e)
    return np.where(a <= delta, 0.5 * e**2, delta * (a - 0.5 * delta))


def np_focal(x: np.ndarray, y: np.ndarray, alpha: float = 0.25, gamma: float = 2.0):
    p = 1 / (1 + np.exp(-x))
    p_t = np.where(y == 1, p, 1 - p)
    alpha_t = np.where(y == 1, alpha, 1 - alpha)
    return -alpha_t * (1 - p_t) ** gamma * np.log(p_t)


def hand_detection_loss(out: dict, tgt: dict, gamma: float, beta: float = 1 / 9):
    """Every term written out image by image in float64."""
    labels = np.asarray(tgt["labels"])
    logits = np.asarray(out["cls_logits"], np.float64)
    b, a, k = logits.shape
    cls_i, box_i, dist_i, has = [], [], [], []
    for i in range(b):
        pos = labels[i] >= 0
        n = pos.sum()
        c = 0.0
        for j in range(a):
            if labels[i, j] == -2:
                continue  # ignored: no classification loss
            onehot = np.array([1.0 if labels[i, j] == cls else 0.0 for cls in range(k)])
            c += np_focal(logits[i, j], onehot).sum()
        cls_i.append(c / max(n, 1))
        e_box = np.asarray(out["box_deltas"], np.float64)[i, pos] - np.asarray(tgt["box"])[i, pos]
        box_i.append(np_smooth_l1(e_box, beta).sum() / (4 * n) if n else 0.0)
        e_d = np.asarray(out["distance"], np.float64)[i, pos] - np.asarray(tgt["distance"])[i, pos]
        dist_i.append(np_huber(e_d).sum() / n if n else 0.0)
        has.append(n > 0)
    cls, box = np.mean(cls_i), np.mean(box_i)
    dist = sum(d for d, h in zip(dist_i, has, strict=True) if h) / max(sum(has), 1)
    return cls + box + gamma * dist, {"cls": cls, "box": box, "distance": dist}


@functools.partial(jax.jit, static_argnums=(1, 2))
def _draw(key: jax.Array, b: int, a: int, k: int = 2):
    ks = jax.random.split(key, 5)
    out = {
        "cls_logits": jax.random.normal(ks[0], (b, a, k)) * 2,
        "box_deltas": jax.random.normal(ks[1], (b, a, 4)) * 0.3,
        "distance": jax.random.uniform(ks[2], (b, a), minval=0, maxval=40),
    }
    tgt = {
        "box": jax.random.normal(ks[3], (b, a, 4)) * 0.3,
        "distance": jax.random.uniform(ks[4], (b, a), minval=0, maxval=40),
    }
    return out, tgt


def small_case(labels: list[list[int]], seed: int = 16):
    """B x 4 anchors x 2 classes of random outputs and targets."""
    out, tgt = _draw(jax.random.key(seed), len(labels), len(labels[0]))
    return out, dict(tgt, labels=jnp.array(labels, jnp.int32))


LABELS = [[1, -1, -2, 0], [-1, 0, -1, -1]]  # image 0: two positives + one ignore; image 1: one


@pytest.mark.parametrize("gamma", [1.0, 2.5, 0.0])
def test_detection_loss_by_hand(gamma: float) -> None:
    out, tgt = small_case(LABELS)
    total, terms = jit_loss(out, tgt, distance_loss=huber_loss, distance_weight=gamma)
    want_total, want = hand_detection_loss(out, tgt, gamma)
    for key in ("cls", "box", "distance"):
        assert float(terms[key]) == pytest.approx(want[key], rel=1e-5), key
    assert float(total) == pytest.approx(want_total, rel=1e-5)
    assert float(terms["loss"]) == float(total)
    assert float(terms["num_pos"]) == pytest.approx(1.5)
    # gamma weights only the distance term, which is reported even when gamma = 0.
    assert float(total) == pytest.approx(
        float(terms["cls"] + terms["box"] + gamma * terms["distance"]), rel=1e-6
    )
    assert float(terms["distance"]) > 0


def test_ignored_anchor_has_no_effect() -> None:
    out, tgt = small_case(LABELS)
    _, base = jit_loss(out, tgt)
    wild = dict(out, cls_logits=out["cls_logits"].at[0, 2].set(50.0),
                box_deltas=out["box_deltas"].at[0, 2].set(9.0),
                distance=out["distance"].at[0, 2].set(1e3))
    _, moved = jit_loss(wild, tgt)
    for key in ("cls", "box", "distance"):
        assert float(moved[key]) == pytest.approx(float(base[key]), rel=1e-6)


def test_image_without_objects() -> None:
    out, tgt = small_case([[-1, -1, -1, -1]])
    total, terms = jit_loss(out, tgt)
    assert float(terms["box"]) == 0.0 and float(terms["distance"]) == 0.0
    want = np_focal(np.asarray(out["cls_logits"], np.float64), np.zeros((1, 4, 2))).sum()
    assert float(terms["cls"]) == pytest.approx(want, rel=1e-5)  # divided by max(1, 0) = 1
    assert np.isfinite(float(total))
    grads = jax.jit(jax.grad(lambda o: detection_loss(o, tgt)[0]))(out)
    assert all(np.all(np.isfinite(g)) for g in jax.tree.leaves(grads))
    np.testing.assert_array_equal(grads["box_deltas"], 0.0)
    np.testing.assert_array_equal(grads["distance"], 0.0)


def test_no_objects_through_assign_targets() -> None:
    anchors = jnp.array([[0, 0, 10, 10], [5, 5, 20, 20], [30, 0, 50, 10]], jnp.float32)
    batch = {
        "boxes": jnp.zeros((2, 4, 4)),
        "labels": jnp.zeros((2, 4), jnp.int32),
        "distances": jnp.zeros((2, 4)),
        "box_valid": jnp.zeros((2, 4), bool),
    }

    def loss(outputs: dict) -> jax.Array:
        t = assign_targets(anchors, batch, Matcher())
        # A user loss with a log: NaN at non-positive anchors unless they are masked safely.
        log_loss = lambda p, q: (jnp.log(p) - jnp.log(q)) ** 2
        return detection_loss(outputs, t, distance_loss=log_loss)

    out = {
        "cls_logits": jnp.full((2, 3, 2), -100.0).at[0, 0, 0].set(100.0),
        "box_deltas": jnp.full((2, 3, 4), 50.0),
        "distance": jnp.array([[-5.0, 0.0, 1e4], [0.0, 0.0, 0.0]]),
    }
    (total, terms), grads = jax.jit(jax.value_and_grad(loss, has_aux=True))(out)
    assert float(terms["num_pos"]) == 0.0
    assert float(terms["box"]) == 0.0 and float(terms["distance"]) == 0.0
    assert np.isfinite(float(total))
    assert all(np.all(np.isfinite(g)) for g in jax.tree.leaves(grads))


def test_without_distance_output_the_loss_has_no_distance_term() -> None:
    """A RetinaNet (no `distance` output): cls + box exactly, distance reported as 0, and the
    gradient reaches the two heads it has."""
    out, tgt = small_case(LABELS)
    _, want = hand_detection_loss(out, tgt, 1.0)
    plain = {k: v for k, v in out.items() if k != "distance"}
    total, terms = jit_loss(plain, tgt, distance_weight=3.0)
    assert float(terms["distance"]) == 0.0
    assert float(terms["cls"]) == pytest.approx(want["cls"], rel=1e-5)
    assert float(terms["box"]) == pytest.approx(want["box"], rel=1e-5)
    assert float(total) == pytest.approx(want["cls"] + want["box"], rel=1e-5)
    grads = jax.jit(jax.grad(lambda o: detection_loss(o, tgt)[0]))(plain)
    assert set(grads) == {"cls_logits", "box_deltas"}
    assert float(jnp.abs(grads["box_deltas"]).sum()) > 0


def test_distance_averaged_over_images_with_positives_only() -> None:
    out, tgt = small_case([[1, -1, 0, -1], [-1, -1, -1, -1]])
    _, both = jit_loss(out, tgt)
    one = jax.tree.map(lambda x: x[:1], (out, tgt))
    _, first = jit_loss(*one)
    # The empty image does not halve the distance term ...
    assert float(both["distance"]) == pytest.approx(float(first["distance"]), rel=1e-6)
    assert float(both["distance"]) > 0
    # ... while box (and cls) are plain means over the two images.
    assert float(both["box"]) == pytest.approx(0.5 * float(first["box"]), rel=1e-6)
    _, want = hand_detection_loss(out, tgt, 1.0)
    assert float(both["distance"]) == pytest.approx(want["distance"], rel=1e-5)
    assert float(both["cls"]) == pytest.approx(want["cls"], rel=1e-5)


@pytest.mark.parametrize("name", sorted(DISTANCE_LOSSES))
def test_detection_loss_gradients_finite_at_extremes(name: str) -> None:
    out, tgt = small_case(LABELS)
    out = {
        "cls_logits": jnp.where(jnp.arange(2) == 0, 100.0, -100.0) * jnp.ones((2, 4, 2)),
        "box_deltas": out["box_deltas"] * 1e3,
        "distance": jnp.full((2, 4), 1e4),
    }
    fn = resolve_distance_loss(name)
    (total, _), grads = jax.jit(jax.value_and_grad(
        lambda o: detection_loss(o, tgt, distance_loss=fn), has_aux=True
    ))(out)
    assert np.isfinite(float(total))
    assert all(np.all(np.isfinite(g)) for g in jax.tree.leaves(grads))
    assert float(jnp.abs(grads["distance"]).sum()) > 0


# --------------------------------------------------------------------- choosing the loss


def test_resolve_distance_loss() -> None:
    assert resolve_distance_loss("l1") is l1_loss
    assert resolve_distance_loss("l2") is l2_loss
    assert resolve_distance_loss("logcosh") is log_cosh_loss
    # Names with a parameter bind it.
    assert ev(resolve_distance_loss("huber", huber_delta=1.0), 3.0) == pytest.approx(2.5)
    assert ev(resolve_distance_loss("smoothl1", smoothl1_beta=2.0), 3.0) == pytest.approx(2.0)
    custom = lambda p, t: (p - t) ** 4
    assert resolve_distance_loss(custom) is custom
    assert resolve_distance_loss("distinajax.losses:l1_loss") is losses.l1_loss
    with pytest.raises(ValueError, match="cannot be imported"):
        resolve_distance_loss("distinajax.losses:no_such_loss")
    with pytest.raises(ValueError, match="cannot be imported"):
        resolve_distance_loss("no_such_module_xyz:fn")
    with pytest.raises(ValueError, match="not callable"):
        resolve_distance_loss("distinajax.losses:DISTANCE_LOSSES")
    with pytest.raises(ValueError) as info:
        resolve_distance_loss("nope")
    for name in ("huber", "l1", "l2", "logcosh", "smoothl1"):
        assert name in str(info.value)


def test_loss_config_validates_and_binds() -> None:
    with pytest.raises(ConfigError) as info:
        LossConfig(distance_loss="nope")
    assert "huber" in str(info.value) and "logcosh" in str(info.value)
    with pytest.raises(ConfigError):
        LossConfig(distance_weight=-1.0)
    LossConfig(distance_loss="distinajax.losses:l1_loss")  # import paths are accepted
    out, tgt = small_case(LABELS)
    cfg = LossConfig(distance_loss="l1", distance_weight=2.0)
    total, terms = jax.jit(make_detection_loss(cfg))(out, tgt)
    ref_total, _ = jit_loss(out, tgt, distance_loss=l1_loss, distance_weight=2.0)
    assert float(total) == pytest.approx(float(ref_total), rel=1e-6)
    # An explicit override wins over the config's name.
    _, over = jax.jit(make_detection_loss(cfg, distance_loss=l2_loss))(out, tgt)
    _, ref2 = jit_loss(out, tgt, distance_loss=l2_loss)
    assert float(over["distance"]) == pytest.approx(float(ref2["distance"]), rel=1e-6)
    # The default (huber, delta 0.5) matches the hand computation.
    _, default = jax.jit(make_detection_loss(LossConfig()))(out, tgt)
    _, want = hand_detection_loss(out, tgt, 1.0)
    assert float(default["distance"]) == pytest.approx(want["distance"], rel=1e-5)


def test_a_distance_loss_passed_in_code_is_recorded_so_resume_rebuilds_it(tiny_config,
                                                                        tmp_path) -> None:
    """train_and_evaluate(distance_loss=fn) writes fn's import path into config.json (it
    wrote "huber" before, so `--resume` silently went on with Huber). A function no import
    path reaches is recorded as unimportable, and rebuilding it from config.json says what
    to do instead of training with another loss."""
    from distinajax import config as config_lib
    from distinajax.training.loop import setup_run

    assert losses.distance_loss_path(losses.l1_loss) == "distinajax.losses:l1_loss"
    assert losses.distance_loss_path("l2") == "l2"
    assert losses.resolve_distance_loss("distinajax.losses:l1_loss") is losses.l1_loss
    unnamed = losses.distance_loss_path(lambda p, t: jnp.abs(p - t))
    assert unnamed.startswith(losses.UNIMPORTABLE)
    with pytest.raises(ConfigError, match="pass it again"):
        losses.resolve_distance_loss(unnamed)
    with pytest.raises(ConfigError, match="pass it again"):
        LossConfig(distance_loss=unnamed).distance_loss and losses.make_detection_loss(
            LossConfig(distance_loss=unnamed))
    run = setup_run(tiny_config, tmp_path / "run", resume=False, overwrite=False,
                    distance_loss=losses.l1_loss, log=lambda s: None)
    run.ckpt.close()
    saved = config_lib.load(tmp_path / "run" / "config.json")
    assert saved.loss.distance_loss == "distinajax.losses:l1_loss"


# -------------------------------------------------------------- distance uncertainty


LOG4, LOG3 = math.log(4.0), math.log(3.0)


def test_nll_analytic_values():
    # d = 12, d* = 10, b = s = 4: Laplace 2/4 + ln 4, Gaussian 4/(2*16) + ln 4.
    f = lambda fn, p, t, s: float(fn(jnp.float32(p), jnp.float32(t), jnp.float32(s)))  # noqa: E731
    assert f(laplace_nll, 12, 10, LOG4) == pytest.approx(0.5 + 1.3862944, abs=1e-6)
    assert f(gaussian_nll, 12, 10, LOG4) == pytest.approx(0.125 + 1.3862944, abs=1e-6)
    assert f(laplace_nll, 30, 36, LOG3) == pytest.approx(2.0 + 1.0986123, abs=1e-6)
    # The clamp [ln 0.1, ln 150]: a log-scale of -10 acts as b = 0.1, of +10 as b = 150.
    assert f(laplace_nll, 12, 10, -10.0) == pytest.approx(20.0 - 2.3025851, abs=1e-4)
    assert f(laplace_nll, 12, 10, 10.0) == pytest.approx(2 / 150 + 5.0106353, abs=1e-5)
    assert f(gaussian_nll, 12, 10, -10.0) == pytest.approx(0.5 * 4 / 0.01 - 2.3025851, abs=1e-3)
    np.testing.assert_allclose([LOG_SCALE_MIN, LOG_SCALE_MAX], np.log([0.1, 150.0]))


@pytest.mark.parametrize("fn", [laplace_nll, gaussian_nll])
def test_nll_gradient_wrt_log_scale_is_zero_at_the_error(fn):
    # Laplace: d/dlog b = 1 - |e|/b = 0 at b = |e|; Gaussian: 1 - e^2/s^2 = 0 at s = |e|.
    grad = jax.grad(fn, argnums=2)
    for pred, target in ((12.0, 10.0), (7.0, 10.0), (40.0, 33.5)):
        at = jnp.float32(math.log(abs(pred - target)))
        assert float(grad(jnp.float32(pred), jnp.float32(target), at)) == pytest.approx(
            0.0, abs=1e-5)
        # below the optimum the NLL wants a larger scale, above it a smaller one
        assert float(grad(jnp.float32(pred), jnp.float32(target), at - 0.5)) < 0
        assert float(grad(jnp.float32(pred), jnp.float32(target), at + 0.5)) > 0


def _loss_inputs(with_scale: bool):
    out = {
        "cls_logits": jnp.array([[[-2.0, 1.0], [0.5, -1.0], [1.5, 0.0]]]),
        "box_deltas": jnp.array([[[0.1, 0.0, -0.2, 0.3], [0.0] * 4, [0.2, 0.1, 0.0, -0.1]]]),
        "distance": jnp.array([[12.0, 5.0, 30.0]]),
    }
    if with_scale:
        out["distance_log_scale"] = jnp.array([[LOG4, 0.0, LOG3]])
    tgt = {"labels": jnp.array([[0, -1, 1]]), "box": jnp.zeros((1, 3, 4)),
           "distance": jnp.array([[10.0, 0.0, 36.0]])}
    return out, tgt


def test_detection_loss_uses_the_nll_weighted_by_gamma():
    out, tgt = _loss_inputs(True)
    cfg = config_lib.LossConfig(distance_weight=0.5)
    total, terms = jax.jit(make_detection_loss(cfg, uncertainty="laplace"))(out, tgt)
    want = ((0.5 + math.log(4)) + (2.0 + math.log(3))) / 2  # mean over the 2 positives
    assert float(terms["distance"]) == pytest.approx(want, rel=1e-6)
    assert float(total) == pytest.approx(
        float(terms["cls"] + terms["box"]) + 0.5 * want, rel=1e-6)
    _, g = jax.jit(make_detection_loss(cfg, uncertainty="gaussian"))(out, tgt)
    assert float(g["distance"]) == pytest.approx(
        ((0.125 + math.log(4)) + (36 / 18 + math.log(3))) / 2, rel=1e-6)
    # The background anchor's log-scale gets no gradient.
    grads = jax.grad(lambda o: make_detection_loss(cfg, uncertainty="laplace")(o, tgt)[0])(out)
    assert float(grads["distance_log_scale"][0, 1]) == 0.0
    # Off: the plain distance losses as before, whatever the outputs lack.
    plain, _ = _loss_inputs(False)
    _, t = make_detection_loss(config_lib.LossConfig(distance_loss="l1"))(plain, tgt)
    assert float(t["distance"]) == pytest.approx((2.0 + 6.0) / 2)


def test_loss_and_outputs_must_agree():
    out, tgt = _loss_inputs(True)
    with pytest.raises(ValueError, match="log-scale but the loss has no distance_nll"):
        detection_loss(out, tgt)
    plain, _ = _loss_inputs(False)
    with pytest.raises(ValueError, match="outputs have no distance_log_scale"):
        detection_loss(plain, tgt, distance_nll=laplace_nll)
    with pytest.raises(ConfigError, match="distance_uncertainty='cauchy'"):
        make_detection_loss(config_lib.LossConfig(), uncertainty="cauchy")
