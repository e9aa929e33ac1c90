"""One kernel over several inputs (a head's layer over the pyramid levels): the Winograd weight
gradient over all levels (winograd.weight_grad_levels, conv_impl.conv_levels_planned), the
tuner's choice between it and the per-level forms, layers.Conv and the heads on a list."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from distinajax.models import conv_impl, conv_tuner, heads, layers, winograd
from distinajax.models.conv_impl import Geometry, Plan

DIMS = conv_impl.DIMS
SAME = ((1, 1), (1, 1))
# a pyramid's sizes, odd ones included (half tiles), down to a 1x1 level
SIZES = [(12, 16), (6, 8), (3, 4), (2, 2), (1, 1)]


def _levels(seed, cin, cout, dtype=jnp.float32, sizes=SIZES, b=2):
    r = np.random.default_rng(seed)
    xs = [jnp.asarray(r.normal(size=(b, h, w, cin)), dtype) for h, w in sizes]
    gs = [jnp.asarray(r.normal(size=(b, h, w, cout)), dtype) for h, w in sizes]
    k = jnp.asarray(r.normal(size=(3, 3, cin, cout)) / np.sqrt(9 * cin), dtype)
    return xs, gs, k


def _rel(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    assert a.shape == b.shape
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def _lax_grads(xs, k, gs):
    """(outputs, input gradients, kernel gradient) of lax's convolution, float32, highest."""
    def f(k, xs):
        return [lax.conv_general_dilated(x, k, (1, 1), SAME, dimension_numbers=DIMS,
                                         precision="highest") for x in xs]
    f32 = lambda t: [a.astype(jnp.float32) for a in t]  # noqa: E731
    ys, vjp = jax.vjp(f, k.astype(jnp.float32), f32(xs))
    dk, dxs = vjp(f32(gs))
    return ys, dxs, dk


@pytest.mark.parametrize("batched", [True, False], ids=["batched", "planes"])
def test_weight_grad_over_levels_is_the_sum_of_the_levels(batched, monkeypatch):
    monkeypatch.setattr(winograd, "batched", lambda dtype: batched)
    xs, gs, k = _levels(1, 5, 7)
    _, _, dk = _lax_grads(xs, k, gs)
    got = winograd.weight_grad_levels(xs, gs, [SAME] * len(xs))
    assert _rel(got, dk) < 2e-6
    # one level: weight_grad itself
    assert _rel(winograd.weight_grad_levels(xs[:1], gs[:1], [SAME]),
                winograd.weight_grad(xs[0], gs[0], SAME)) == 0.0


def _planned(level_dw, plan=conv_impl.XLA_PLAN, calls=None):
    def pick(geos):
        if calls is not None:
            calls.append(geos)
        return level_dw
    return lambda k, xs: conv_impl.conv_levels_planned(
        xs, k, (1, 1), SAME, dimension_numbers=DIMS, planner=lambda g: plan, level_dw=pick)


@pytest.mark.parametrize("plan", [Plan("xla", "xla", "xla"), Plan("wino", "taps", "ctaps"),
                                  Plan("im2col", "wino", "gcol")], ids=str)
@pytest.mark.parametrize("level_dw", conv_impl.LEVEL_DW_FORMS)
def test_conv_levels_equals_lax_per_level(level_dw, plan):
    """Outputs and input gradients are each level's plan; the kernel gradient is the sum over
    the levels in either weight-gradient form, to float32 round-off."""
    xs, gs, k = _levels(2, 6, 4)
    ys_ref, dxs_ref, dk_ref = _lax_grads(xs, k, gs)
    calls: list = []
    fn = _planned(level_dw, plan, calls)
    ys, vjp = jax.vjp(fn, k, xs)
    dk, dxs = vjp(gs)
    assert len(calls) == 1 and [g.in_hw for g in calls[0]] == SIZES
    for a, b in zip(ys + dxs, ys_ref + dxs_ref, strict=True):
        assert _rel(a, b) < 2e-6
    assert _rel(dk, dk_ref) < 2e-6
    # inference (nothing differentiates): the same outputs, and no weight-gradient choice
    for a, b in zip(jax.jit(fn)(k, xs), ys, strict=True):
        assert _rel(a, b) < 1e-6
    assert len(calls) == 1


def test_conv_levels_bfloat16_stays_near_float32():
    """In bfloat16 the merged weight gradient is as near float32's as the per-level sum
    (seeds 3-8 on a Zen 5: merged 4.0-4.8e-3 of the largest value, per level 4.1-6.3e-3)."""
    xs, gs, k = _levels(3, 16, 16, jnp.bfloat16)
    _, _, dk_ref = _lax_grads(xs, k, gs)
    errs = {}
    for form in conv_impl.LEVEL_DW_FORMS:
        _, vjp = jax.vjp(_planned(form, Plan("wino", "wino", "wino")), k, xs)
        dk, _ = vjp(gs)
        assert dk.dtype == jnp.bfloat16
        errs[form] = _rel(dk.astype(jnp.float32), dk_ref)
    assert errs["wino"] < 1.5e-2 and errs["wino"] < 2 * errs["each"], errs


def test_conv_levels_only_merges_3x3_stride1_and_checks_its_choice():
    xs, _, _ = _levels(4, 3, 2, sizes=[(8, 8), (4, 4)])
    k1 = jnp.ones((1, 1, 3, 2))
    calls: list = []
    ys = conv_impl.conv_levels_planned(xs, k1, (1, 1), ((0, 0), (0, 0)), dimension_numbers=DIMS,
                                       planner=lambda g: Plan("im2col", "im2col", "im2col"),
                                       level_dw=lambda geos: calls.append(geos) or "wino")
    assert calls == [] and len(ys) == 2  # a 1x1 kernel: each level on its own
    k3 = jnp.ones((3, 3, 3, 2))
    with pytest.raises(ValueError, match="level_dw 'fused'"):
        jax.grad(lambda k: sum(jnp.sum(y) for y in _planned("fused")(k, xs)))(k3)
    with pytest.raises(ValueError, match="'wino' is for 3x3 stride-1"):
        conv_impl.conv_levels_planned(xs, jnp.ones((5, 5, 3, 2)), (1, 1), SAME,
                                      dimension_numbers=DIMS, level_dw=lambda g: "each",
                                      planner=lambda g: Plan("wino", "xla", "xla"))


# ------------------------------------------------------------------------------ the tuner
GEOS = tuple(Geometry(1, hw, (3, 3), 8, 8, (1, 1), "bfloat16") for hw in [(16, 32), (8, 16)])


class FakeLevelTimer:
    def __init__(self, ms):
        self.ms, self.calls = ms, []

    def __call__(self, form, geos, plans):
        self.calls.append((form, conv_tuner.levels_key(geos), plans))
        return self.ms[form] / 1e3


def _fake_pass_timer(pass_, form, g):
    return {"wino": 1.0}.get(form, 2.0) / 1e3


@pytest.fixture
def tuning_on(monkeypatch):
    monkeypatch.setenv(conv_tuner.TUNING_ENV, "on")


def test_tuner_times_both_level_forms_caches_and_records(tmp_path, tuning_on):
    timer = FakeLevelTimer({"each": 3.0, "wino": 2.0})
    tuner = conv_tuner.Tuner(cache_dir=tmp_path / "cache", timer=_fake_pass_timer,
                             level_timer=timer)
    assert tuner.level_dw(GEOS) == "wino"
    key = conv_tuner.levels_key(GEOS)
    assert key == "levels_b1_16x32+8x16_k3x3_8-8_s1x1_bfloat16"
    # "each" is timed with every level's own tuned plan
    assert [c[0] for c in timer.calls] == ["each", "wino"]
    assert timer.calls[0][2] == tuple(tuner.plan(g) for g in GEOS)
    assert tuner.level_dw(GEOS) == "wino" and len(timer.calls) == 2  # chosen once
    assert "1 shared-kernel weight gradients (1 tuned)" in tuner.summary()
    again = conv_tuner.Tuner(cache_dir=tmp_path / "cache", timer=_fake_pass_timer,
                             level_timer=FakeLevelTimer({"each": 1.0, "wino": 2.0}))
    assert again.level_dw(GEOS) == "wino" and again.level_timer.calls == []
    assert again.chosen[key]["source"] == "cache"
    run = tmp_path / "run"
    run.mkdir()
    tuner.record(run)
    assert json.loads((run / conv_tuner.RECORD_FILE).read_text())["plans"][key]["level_dw"] \
        == "wino"
    other = conv_tuner.Tuner(cache_dir=tmp_path / "other", timer=_fake_pass_timer,
                             level_timer=FakeLevelTimer({"each": 1.0, "wino": 2.0}))
    assert other.load_recorded(run) == 3  # two plans and the level choice
    assert other.level_dw(GEOS) == "wino" and other.level_timer.calls == []
    assert other.chosen[key]["source"] == "recorded"


def test_tuner_level_rule_without_tuning_or_budget(tmp_path, monkeypatch, tuning_on):
    timer = FakeLevelTimer({"each": 3.0, "wino": 2.0})
    spent = conv_tuner.Tuner(cache_dir=tmp_path, timer=_fake_pass_timer, level_timer=timer,
                             budget_s=0.0)
    assert spent.level_dw(GEOS) == "each" and timer.calls == []
    assert spent.chosen[conv_tuner.levels_key(GEOS)]["source"] == "rule (tuning budget spent)"
    monkeypatch.setenv(conv_tuner.TUNING_ENV, "off")
    off = conv_tuner.Tuner(cache_dir=tmp_path, timer=_fake_pass_timer, level_timer=timer)
    assert off.level_dw(GEOS) == "each" and timer.calls == []
    assert not off.cache_path.exists()


def test_real_level_timings_run(tmp_path, tuning_on):
    """The real timer compiles and runs both forms of a small level set."""
    geos = tuple(Geometry(1, hw, (3, 3), 8, 8, (1, 1), "float32") for hw in [(8, 8), (4, 4)])
    plans = (Plan("xla", "xla", "taps"), Plan("xla", "xla", "xla"))
    for form in conv_impl.LEVEL_DW_FORMS:
        assert 0.0 < conv_tuner.time_level_dw(form, geos, plans, reps=1) < 10.0


# -------------------------------------------------------------------- layers.Conv, heads
def _init_both(module, xs):
    """(params from the list call, params from per-level calls, outputs of each)."""
    key = jax.random.key(16)
    v_list = module.init(key, xs)
    v_one = module.init(key, xs[0])
    ys_list = module.apply(v_list, xs)
    ys_one = [module.apply(v_one, x) for x in xs]
    return v_list, v_one, ys_list, ys_one


@pytest.mark.parametrize("impl", ["xla", "auto"])
def test_conv_on_a_list_has_nn_convs_parameters_and_outputs(impl, tmp_path, monkeypatch):
    monkeypatch.setenv(conv_tuner.CACHE_ENV, str(tmp_path))
    monkeypatch.setenv(conv_tuner.BUDGET_ENV, "0")  # auto: the rule, no timing
    xs, _, _ = _levels(5, 4, 6, sizes=[(8, 12), (4, 6), (2, 3)])
    for dtype in (jnp.float32, jnp.bfloat16):
        mod = layers.conv(6, 3, dtype=dtype, conv_impl=impl, name="c")
        v_list, v_one, ys_list, ys_one = _init_both(mod, xs)
        assert jax.tree.structure(v_list) == jax.tree.structure(v_one)
        assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(v_list),
                                                        jax.tree.leaves(v_one), strict=True))
        for a, b in zip(ys_list, ys_one, strict=True):
            assert a.dtype == dtype and _rel(a.astype(jnp.float32), b.astype(jnp.float32)) == 0.0
    with pytest.raises(ValueError, match="a list of inputs takes 2-D"):
        layers.Conv(4, (3, 3), padding="SAME").init(jax.random.key(0), xs)


@pytest.mark.parametrize("kind", ["base", "bottleneck", "cbam", "dynamicbranching"])
def test_heads_on_the_list_of_levels_equal_per_level_calls(kind):
    """Parameters, outputs and (BatchNorm in training) the running statistics: the list call
    is the per-level calls, bit for bit."""
    xs, _, _ = _levels(6, 8, 8, sizes=[(8, 16), (4, 8), (2, 4)])
    head = heads.make_distance_head(kind, 3, channels=8, norm_kind="batch")
    key = jax.random.key(16)
    v = head.init(key, xs, True)
    assert jax.tree.structure(v) == jax.tree.structure(head.init(key, xs[0], True))
    mutable = ["batch_stats"] if "batch_stats" in v else []
    ys, upd = head.apply(v, xs, True, mutable=mutable)
    state, want = v, []
    for x in xs:
        y, u = head.apply(state, x, True, mutable=mutable)
        want.append(y)
        state = {**state, **u}
    for a, b in zip(ys, want, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for a, b in zip(jax.tree.leaves(upd), jax.tree.leaves({k: state[k] for k in mutable}),
                    strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    cls = heads.ClassificationHead(3, 2, channels=8, depth=2)
    v_list, v_one, c_list, c_one = _init_both(cls, xs)
    for a, b in zip(c_list, c_one, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
