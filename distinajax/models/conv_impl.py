"""The convolution implementations a model can run, as `lax.conv_general_dilated` callables.

`flax.linen.Conv` takes its convolution as a field (`conv_general_dilated=`); `layers.conv`
passes the one named by `model.conv_impl`:

  "xla"           `lax.conv_general_dilated` itself: XLA's forward and both gradients.
  "matmul_wgrad"  `conv_general_dilated_matmul_wgrad`: XLA's forward and input gradient, the
                  weight gradient as plain matrix products (below).
  "matmul"        `conv_general_dilated_matmul`: forward, input gradient and weight gradient
                  all as products (models/conv_matmul.py), so that a bfloat16 model runs all
                  its convolution work as bfloat16 x bfloat16 -> float32 products.
  "auto"          on CPU `conv_general_dilated_measured`: per convolution shape, each pass in
                  the form measured fastest (`measured_plan`); xla elsewhere.

Each runs a `Plan` per convolution: for each pass (fwd, dx, dw) "xla" (lax's own) or a
conv_matmul form ("im2col": one long-K product over the patch matrix; "taps": one product per
kernel offset, accumulated), and optionally `infer`, the forward used when nothing
differentiates the convolution (inference and validation run the custom VJP's primal, training
its fwd rule). A custom VJP holds the plan; the parameters, their names and
their init are the same for every implementation, and the numbers agree to float32
round-off (tests/test_conv_impl.py checks every form on every geometry the model uses).

`conv_levels_planned` runs one kernel over several inputs (a head's layer over the pyramid
levels, `layers.Conv` on a list): each input's passes as its plan says, and for a 3x3
stride-1 kernel the weight gradient over all inputs either as each input's own form, summed,
or as one Winograd weight gradient over all their tiles (`LEVEL_DW_FORMS`, chosen by the
tuner where a gradient is taken).

Why: XLA's CPU backend runs the forward and input-gradient convolutions of a ResNet at a good
share of the machine's matmul speed, but the weight-gradient convolution (a convolution of the
input with the output gradient, contracted over batch and space) falls to a slow generic Eigen
path at a fraction of that. The matmul weight gradient is one product per kernel offset (i, j):

    dW[i, j] = X_ij^T @ G,   X_ij = x_padded[:, i*dh :: sh, j*dw :: sw, :]  [B*Ho*Wo, Cin]
                             G    = output gradient                        [B*Ho*Wo, Cout]

For a 1x1 convolution that is a single matmul. The k*k offsets run as a `lax.scan`, one
slice and one matmul per step, which keeps XLA from holding all k*k slice copies at once.
Where Cin is small (the 7x7 stem on RGB input, CBAM's 2-channel 7x7) the slices are instead
concatenated into one [N, k*k*Cin] patch matrix (im2col): one larger product for k*k thin
ones. `wgrad="auto"` (the default) uses the matmuls only where they were measured faster
than XLA's weight gradient on this project's 2-core AVX-512 CPU (`use_matmul_wgrad`).

Supported: NHWC input, HWIO kernel, NHWC output (what nn.Conv passes for 2-D input); padding
"SAME", "VALID" or (low, high) pairs (negative values crop, as in lax); any positive strides
and kernel dilation. Not supported (a ValueError): other layouts, input dilation,
`feature_group_count` or `batch_group_count` != 1.

Dtypes are lax's: the operands arrive in the compute dtype (nn.Conv's `promote_dtype` casts
a float32 kernel to bfloat16 in a bfloat16 model, outside this function), the weight-gradient
matmuls accumulate in float32 and return the kernel operand's dtype.

bfloat16, measured against the former FastConv (which cast inside its VJP and so returned
the float32 accumulation unrounded): the weight gradient is now rounded to bf16 once, as
XLA's own bf16 gradient is. Per layer (3x3 and 1x1, 64-256 channels, 24x40 input) it moves
by 2.4-2.9e-3 of the gradient's largest value; its error against float32 goes from
2.0-2.9e-3 to 3.2-3.7e-3, the same as XLA's bf16 gradient. Through the tiny preset's whole
model the bf16 forward dominates: kernel gradients are 3.9 % (median leaf, of its max) from
float32's, as with XLA (3.9 %), against 4.6 % before; float32 is unchanged bit for bit.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from distinajax.models import conv_matmul, winograd

Pads = tuple[tuple[int, int], tuple[int, int]]
ConvGeneralDilated = Callable[..., jax.Array]

DIMS = ("NHWC", "HWIO", "NHWC")
# Below this many input channels the weight gradient is one im2col matmul, not k*k thin ones.
IM2COL_MAX_CIN = 16
# wgrad="auto": the matmul weight gradient where it was measured faster than XLA's on the
# 2-core AVX-512 Xeon (docs/machines.md): every 1x1 convolution (one matmul, no slicing),
# and k x k ones with at least this many input or output channels. Below it (the 7x7 stem on
# RGB, ResNet layer1's 64 -> 64 3x3, CBAM's 2 -> 1 7x7) the k*k long-K matmuls over
# B*Ho*Wo rows lose to XLA's own weight-gradient convolution.
MATMUL_WGRAD_MIN_CHANNELS = 128
WGRAD_MODES = ("auto", "matmul", "xla")
# matmul: im2col (k*k copies of the input in one patch matrix) up to this many elements of
# it, per-tap products above (one tap copy at a time).
MATMUL_IM2COL_MAX_ELEMENTS = 1 << 24


def use_matmul_wgrad(kernel_hw: Sequence[int], cin: int, cout: int, mode: str = "auto") -> bool:
    """Whether the weight gradient of this convolution is formed as matmuls."""
    if mode not in WGRAD_MODES:
        raise ValueError(f"wgrad={mode!r}; valid: {list(WGRAD_MODES)}")
    if mode != "auto":
        return mode == "matmul"
    return tuple(kernel_hw) == (1, 1) or max(cin, cout) >= MATMUL_WGRAD_MIN_CHANNELS


def _pair(v: int | Sequence[int] | None, what: str) -> tuple[int, int]:
    if v is None:
        return 1, 1
    if isinstance(v, (int, np.integer)):
        return int(v), int(v)
    v = tuple(int(a) for a in v)
    if len(v) != 2:
        raise ValueError(f"{what} must be an int or 2 ints, got {v!r}")
    return v  # type: ignore[return-value]


def normalize_padding(
    padding: str | int | Sequence[int] | Sequence[tuple[int, int]],
    in_hw: Sequence[int],
    kernel_hw: Sequence[int],
    strides: tuple[int, int],
    dilation: tuple[int, int],
) -> Pads:
    """Any accepted padding form -> ((top, bottom), (left, right))."""
    if isinstance(padding, str):
        eff = [(k - 1) * d + 1 for k, d in zip(kernel_hw, dilation, strict=True)]
        pads = lax.padtype_to_pads(tuple(in_hw), eff, strides, padding.upper())
        return tuple((int(lo), int(hi)) for lo, hi in pads)  # type: ignore[return-value]
    if isinstance(padding, (int, np.integer)):
        p = int(padding)
        return ((p, p), (p, p))
    items = list(padding)
    if len(items) != 2:
        raise ValueError(f"padding needs one entry per spatial dimension, got {padding!r}")
    out = []
    for it in items:
        if isinstance(it, (int, np.integer)):
            out.append((int(it), int(it)))
        else:
            lo, hi = it
            out.append((int(lo), int(hi)))
    return tuple(out)  # type: ignore[return-value]


def _plain_conv(x, w, strides, pads, dilation, precision, preferred_element_type):
    """The forward convolution: lax's, as the "xla" implementation runs it."""
    return lax.conv_general_dilated(
        x, w, strides, pads, rhs_dilation=dilation, dimension_numbers=DIMS,
        precision=precision, preferred_element_type=preferred_element_type,
    )


def weight_grad_s2d(x, g, kernel_hw, strides, pads, precision=None,
                    preferred_element_type=None) -> jax.Array:
    """dL/dW [kh, kw, Cin, Cout] of a strided convolution (stride s, no dilation) as lax's
    weight gradient of the same convolution rewritten at stride 1 (space-to-depth): the
    padded input [B, Ho' * s, Wo' * s, Cin] -> [B, Ho', Wo', s * s * Cin], the kernel ->
    ceil(k / s) taps of s * s * Cin channels, the taps beyond k dropped at the end. For few
    input channels (the stem on RGB) XLA's own kernels run this far faster than the strided
    weight gradient (docs/performance.md, "The stem's weight gradient")."""
    (sh, sw), (kh, kw) = strides, kernel_hw
    b, h, w, cin = x.shape
    _, ho, wo, cout = g.shape
    qh, qw = -(-kh // sh), -(-kw // sw)
    hp, wp = (ho - 1 + qh) * sh, (wo - 1 + qw) * sw  # the padded rows the output reads
    (top, _), (left, _) = pads
    zero = jnp.zeros((), x.dtype)
    # lax.pad crops where the high padding is negative: rows no output reads.
    xp = lax.pad(x, zero, ((0, 0, 0), (top, hp - h - top, 0), (left, wp - w - left, 0),
                           (0, 0, 0)))
    xs = xp.reshape(b, hp // sh, sh, wp // sw, sw, cin).transpose(0, 1, 3, 2, 4, 5)
    xs = xs.reshape(b, hp // sh, wp // sw, sh * sw * cin)
    k0 = jnp.zeros((qh, qw, sh * sw * cin, cout), x.dtype)  # linear in it: the value is unused
    _, vjp_w = jax.vjp(lambda k: _plain_conv(xs, k, (1, 1), ((0, 0), (0, 0)), (1, 1),
                                             precision, preferred_element_type), k0)
    (d,) = vjp_w(g)
    d = d.reshape(qh, qw, sh, sw, cin, cout).transpose(0, 2, 1, 3, 4, 5)
    return d.reshape(qh * sh, qw * sw, cin, cout)[:kh, :kw]


def weight_grad_gcol(x, g, kernel_hw, pads, dilation, precision=None) -> jax.Array:
    """dL/dW [kh, kw, Cin, Cout] of a stride-1 convolution as ONE product over the padded
    input: dW = Xp^T @ Gp, where Gp [B * Hp * Wp, kh * kw * Cout] holds the k*k shifts of the
    output gradient (Gp[u, (i, j, o)] = g[u - (i, j) * dilation, o], zero outside). The patch
    matrix is built from g, not x, so it is small when Cout is (the heads' output layers:
    256 -> 9 / 36), and x is read once instead of k*k times. P3's 3x3 256 -> 9 weight
    gradient: 4.1 ms against 14.9 for the per-tap products (docs/performance.md, "The
    output layers' weight gradient")."""
    (kh, kw), (dh, dw) = kernel_hw, dilation
    b = x.shape[0]
    cout = g.shape[-1]
    zero = jnp.zeros((), x.dtype)
    xp = lax.pad(x, zero, ((0, 0, 0), (*pads[0], 0), (*pads[1], 0), (0, 0, 0)))
    _, hp, wp, cin = xp.shape
    _, ho, wo, _ = g.shape
    eh, ew = (kh - 1) * dh, (kw - 1) * dw  # hp - ho, wp - wo
    gz = lax.pad(g.astype(x.dtype), zero, ((0, 0, 0), (eh, hp - ho, 0), (ew, wp - wo, 0),
                                           (0, 0, 0)))
    shifts = [lax.slice(gz, (0, eh - i * dh, ew - j * dw, 0),
                        (b, eh - i * dh + hp, ew - j * dw + wp, cout))
              for i in range(kh) for j in range(kw)]
    gp = jnp.concatenate(shifts, axis=-1).reshape(b * hp * wp, kh * kw * cout)
    d = lax.dot_general(xp.reshape(b * hp * wp, cin), gp, (((0,), (0,)), ((), ())),
                        precision=precision, preferred_element_type=jnp.float32)
    return d.reshape(cin, kh, kw, cout).transpose(1, 2, 0, 3)


def weight_grad(x, g, kernel_hw, strides, pads, dilation, precision=None):
    """dL/dW [kh, kw, Cin, Cout] (float32) of a convolution from its input x [B, H, W, Cin]
    and output gradient g [B, Ho, Wo, Cout], as plain matrix products: one im2col product
    where Cin <= IM2COL_MAX_CIN, else one per kernel offset (conv_matmul.weight_grad)."""
    form = "im2col" if x.shape[-1] <= IM2COL_MAX_CIN else "taps"
    return conv_matmul.weight_grad(x, g, kernel_hw, strides, pads, dilation, precision, form)


class Plan(NamedTuple):
    """How each pass of one convolution runs: "xla" (lax's own) or a conv_matmul form
    ("im2col" | "taps"). `fwd` is the forward under differentiation (training); `infer`,
    where given, is the forward when nothing differentiates it (inference, validation), which
    the custom VJP's primal runs: the best forward in the whole compiled model need not be
    the one that pairs best with the backward passes."""

    fwd: str
    dx: str
    dw: str
    infer: str | None = None

    @property
    def primal(self) -> str:
        """The forward form run when no gradient is taken."""
        return self.infer or self.fwd

    @property
    def passes(self) -> tuple[str, str, str, str]:
        """(fwd, dx, dw, primal): every form this plan runs."""
        return self.fwd, self.dx, self.dw, self.primal


XLA_PLAN = Plan("xla", "xla", "xla")
# Forward and input-gradient forms: lax's, the conv_matmul ones, and "wino" (Winograd
# F(2x2, 3x3) products, 3x3 stride-1 convolutions without dilation only; models/winograd.py).
PASS_FORMS = ("xla", *conv_matmul.FORMS, "wino")
# Weight-gradient forms: also "ctaps", the taps of a channel-major copy of the input
# (conv_matmul), "s2d", lax's at stride 1 after space-to-depth (strided convolutions without
# dilation only; weight_grad_s2d), and "gcol", one product over the shifts of the output
# gradient (stride 1 only; weight_grad_gcol).
DW_FORMS = (*PASS_FORMS, "ctaps", "s2d", "gcol")


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4, 5, 6, 7))
def _conv_core(x, w, strides, pads, dilation, precision, preferred_element_type, plan):
    # The primal: what runs when nothing takes a gradient of it (inference).
    return _forward(x, w, strides, pads, dilation, precision, preferred_element_type,
                    plan.primal)


def _forward(x, w, strides, pads, dilation, precision, preferred_element_type, form):
    if form == "xla":
        return _plain_conv(x, w, strides, pads, dilation, precision, preferred_element_type)
    if form == "wino":
        return winograd.forward(x, w, pads, precision, out_dtype=preferred_element_type)
    return conv_matmul.forward(x, w, strides, pads, dilation, precision, form,
                               out_dtype=preferred_element_type)


def _core_fwd(x, w, strides, pads, dilation, precision, preferred_element_type, plan):
    y = _forward(x, w, strides, pads, dilation, precision, preferred_element_type, plan.fwd)
    return y, (x, w)


def input_grad_form(form, x, w, g, strides, pads, dilation, precision=None,
                    preferred_element_type=None) -> jax.Array:
    """dL/dx of one convolution in `form` (a PASS_FORMS name), x's dtype."""
    if form == "xla":  # XLA's own transpose of the forward
        _, vjp_x = jax.vjp(lambda a: _plain_conv(
            a, w, strides, pads, dilation, precision, preferred_element_type), x)
        (dx,) = vjp_x(g)
    elif form == "wino":
        dx = winograd.input_grad(g, w, x.shape, pads, precision)
    else:
        dx = conv_matmul.input_grad(g, w, x.shape, strides, pads, dilation, precision, form)
    return dx.astype(x.dtype)


def weight_grad_form(form, x, w, g, strides, pads, dilation, precision=None,
                     preferred_element_type=None) -> jax.Array:
    """dL/dW of one convolution in `form` (a DW_FORMS name), w's dtype."""
    if form == "xla":  # XLA's weight-gradient convolution
        _, vjp_w = jax.vjp(lambda b: _plain_conv(
            x, b, strides, pads, dilation, precision, preferred_element_type), w)
        (dw,) = vjp_w(g)
    elif form == "wino":
        dw = winograd.weight_grad(x, g, pads, precision)
    elif form == "gcol":
        dw = weight_grad_gcol(x, g, w.shape[:2], pads, dilation, precision)
    elif form == "s2d":
        dw = weight_grad_s2d(x, g, w.shape[:2], strides, pads, precision,
                             preferred_element_type)
    else:
        dw = conv_matmul.weight_grad(x, g, w.shape[:2], strides, pads, dilation, precision,
                                     form)
    return dw.astype(w.dtype)


def forward_form(form, x, w, strides, pads, dilation, precision=None,
                 preferred_element_type=None) -> jax.Array:
    """The forward convolution in `form` (a PASS_FORMS name)."""
    return _forward(x, w, strides, pads, dilation, precision, preferred_element_type, form)


def _core_bwd(strides, pads, dilation, precision, preferred_element_type, plan, res, g):
    x, w = res
    args = (strides, pads, dilation, precision, preferred_element_type)
    return (input_grad_form(plan.dx, x, w, g, *args), weight_grad_form(plan.dw, x, w, g, *args))


_conv_core.defvjp(_core_fwd, _core_bwd)


def _is_nhwc_hwio(lhs_shape, rhs_shape, dimension_numbers) -> bool:
    if dimension_numbers is None:  # lax's default is NCHW / OIHW
        return False
    want = lax.conv_dimension_numbers(lhs_shape, rhs_shape, DIMS)
    return lax.conv_dimension_numbers(lhs_shape, rhs_shape, dimension_numbers) == want


class Geometry(NamedTuple):
    """What a plan may depend on: one convolution's static shape."""

    batch: int
    in_hw: tuple[int, int]
    kernel_hw: tuple[int, int]
    cin: int
    cout: int
    strides: tuple[int, int]
    dtype: str  # the operands' compute dtype: "float32" | "bfloat16"

    @property
    def out_hw(self) -> tuple[int, int]:
        """(Ho, Wo) for "same" padding (the model's; the rule is coarse)."""
        return (-(-self.in_hw[0] // self.strides[0]), -(-self.in_hw[1] // self.strides[1]))

    @property
    def rows(self) -> int:
        """N = B * Ho * Wo, the rows of every product."""
        return self.batch * self.out_hw[0] * self.out_hw[1]


Planner = Callable[[Geometry], Plan]


def wgrad_plan(mode: str = "auto") -> Planner:
    """matmul_wgrad: lax's forward and input gradient, the weight gradient as products where
    `mode` says ("matmul" always, "xla" never, "auto" by `use_matmul_wgrad`)."""
    def plan(g: Geometry) -> Plan:
        if not use_matmul_wgrad(g.kernel_hw, g.cin, g.cout, mode):
            return XLA_PLAN
        return Plan("xla", "xla", "im2col" if g.cin <= IM2COL_MAX_CIN else "taps")
    return plan


def matmul_plan(g: Geometry) -> Plan:
    """matmul: all three passes as products. im2col (one long-K product) where the patch
    matrix is small, per-tap products where it would be large."""
    k2 = g.kernel_hw[0] * g.kernel_hw[1]
    big = g.rows * k2 * max(g.cin, g.cout) > MATMUL_IM2COL_MAX_ELEMENTS
    dx = "taps" if big and g.cout > IM2COL_MAX_CIN else "im2col"
    dw = "im2col" if g.cin <= IM2COL_MAX_CIN else "taps"
    return Plan(_product_forward(g), dx, dw)


def _product_forward(g: Geometry) -> str:
    """matmul's forward form: im2col where the patch matrix is small, per-tap products where
    it would be large."""
    k2 = g.kernel_hw[0] * g.kernel_hw[1]
    big = g.rows * k2 * max(g.cin, g.cout) > MATMUL_IM2COL_MAX_ELEMENTS
    return "taps" if big and g.cin > IM2COL_MAX_CIN else "im2col"


def measured_plan(g: Geometry) -> Plan:
    """auto on CPU: per pass, the form measured fastest for this geometry
    (docs/performance.md, section `conv_impl="matmul"` and `"auto"`)."""
    return _measured_rule(g)


def _checked(lhs, rhs, window_strides, padding, lhs_dilation, rhs_dilation,
             dimension_numbers, feature_group_count, batch_group_count, precision,
             preferred_element_type, name):
    """The arguments of a planned convolution checked and normalised -> (strides, dilation,
    pads, precision, preferred_element_type, Geometry)."""
    if lhs.ndim != 4 or rhs.ndim != 4:
        raise ValueError(f"conv_impl {name} is 2-D only (NHWC input, HWIO kernel), got "
                         f"shapes {lhs.shape} and {rhs.shape}; use conv_impl='xla'")
    if not _is_nhwc_hwio(lhs.shape, rhs.shape, dimension_numbers):
        raise ValueError(f"conv_impl {name} needs dimension_numbers {DIMS} (as "
                         f"nn.Conv passes them), got {dimension_numbers!r}; use conv_impl='xla'")
    if feature_group_count != 1 or batch_group_count != 1:
        raise ValueError(f"conv_impl {name} supports no grouped convolution "
                         f"(feature_group_count={feature_group_count}, batch_group_count="
                         f"{batch_group_count}); use conv_impl='xla'")
    if _pair(lhs_dilation, "lhs_dilation") != (1, 1):
        raise ValueError(f"conv_impl {name} supports no input dilation (lhs_dilation="
                         f"{tuple(lhs_dilation)}); use conv_impl='xla'")
    if lhs.shape[-1] != rhs.shape[2]:
        raise ValueError(f"input has {lhs.shape[-1]} channels, kernel expects {rhs.shape[2]}")
    strides = _pair(window_strides, "window_strides")
    dilation = _pair(rhs_dilation, "rhs_dilation")
    pads = normalize_padding(padding, lhs.shape[1:3], rhs.shape[:2], strides, dilation)
    if isinstance(precision, list):  # a nondiff argument of the custom VJP: hashable
        precision = tuple(precision)
    pet = None if preferred_element_type is None else jnp.dtype(preferred_element_type)
    # A symbolic batch (jax.export's "b") is planned as batch 1, what predict runs most.
    batch = lhs.shape[0] if isinstance(lhs.shape[0], (int, np.integer)) else 1
    geo = Geometry(int(batch), tuple(lhs.shape[1:3]), tuple(rhs.shape[:2]),
                   int(rhs.shape[2]), int(rhs.shape[3]), strides,
                   jnp.result_type(lhs.dtype, rhs.dtype).name)
    return strides, dilation, pads, precision, pet, geo


def _check_plan(plan: Plan, geo: Geometry, strides, dilation, kernel_hw) -> None:
    """A ValueError where `plan` names a form that does not run this convolution."""
    for i, part in enumerate(plan.passes):
        forms = DW_FORMS if i == 2 else PASS_FORMS
        if part not in forms:
            raise ValueError(f"plan {plan} for {geo}: {part!r} is not one of {forms}")
    if plan.dw == "s2d" and (strides == (1, 1) or dilation != (1, 1)):
        raise ValueError(f"plan {plan} for {geo}: dw='s2d' is for strided convolutions "
                         f"without kernel dilation (strides {strides}, dilation {dilation})")
    if "wino" in plan.passes and not winograd.applies(kernel_hw, strides, dilation):
        raise ValueError(f"plan {plan} for {geo}: 'wino' is for 3x3 stride-1 convolutions "
                         f"without dilation (kernel {tuple(kernel_hw)}, strides "
                         f"{strides}, dilation {dilation})")
    if plan.dw == "gcol" and strides != (1, 1):
        raise ValueError(f"plan {plan} for {geo}: dw='gcol' is for stride-1 convolutions "
                         f"(strides {strides})")


def conv_general_dilated_planned(
    lhs: jax.Array,
    rhs: jax.Array,
    window_strides: Sequence[int],
    padding: str | Sequence[tuple[int, int]],
    lhs_dilation: Sequence[int] | None = None,
    rhs_dilation: Sequence[int] | None = None,
    dimension_numbers: Any = None,
    feature_group_count: int = 1,
    batch_group_count: int = 1,
    precision: Any = None,
    preferred_element_type: Any = None,
    *,
    planner: Planner,
    name: str = "matmul",
) -> jax.Array:
    """`lax.conv_general_dilated` (NHWC lhs [B, H, W, Cin], HWIO rhs [kh, kw, Cin, Cout] ->
    NHWC [B, Ho, Wo, Cout]) whose forward, input gradient and weight gradient each run as
    `planner(geometry)` says (a Plan: lax's own or a conv_matmul form). Pass a
    `functools.partial` with the planner to nn.Conv as `conv_general_dilated=`; `name` is
    the conv_impl named in errors."""
    strides, dilation, pads, precision, pet, geo = _checked(
        lhs, rhs, window_strides, padding, lhs_dilation, rhs_dilation, dimension_numbers,
        feature_group_count, batch_group_count, precision, preferred_element_type, name)
    plan = Plan(*planner(geo))
    if plan.passes == XLA_PLAN.passes:  # lax's own, no custom VJP around it
        return _plain_conv(lhs, rhs, strides, pads, dilation, precision, pet)
    _check_plan(plan, geo, strides, dilation, rhs.shape[:2])
    return _conv_core(lhs, rhs, strides, pads, dilation, precision, pet, plan)


# How a shared kernel's weight gradient over several inputs runs (conv_levels_planned): each
# input's own form, the results summed, or one Winograd weight gradient over all of them.
LEVEL_DW_FORMS = ("each", "wino")
LevelPlanner = Callable[[tuple[Geometry, ...]], str]


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4, 5, 6, 7))
def _levels_core(xs, w, pads, precision, preferred_element_type, plans, geos, level_dw):
    return tuple(_forward(x, w, (1, 1), p, (1, 1), precision, preferred_element_type,
                          plan.primal) for x, p, plan in zip(xs, pads, plans, strict=True))


def _levels_fwd(xs, w, pads, precision, preferred_element_type, plans, geos, level_dw):
    ys = tuple(_forward(x, w, (1, 1), p, (1, 1), precision, preferred_element_type, plan.fwd)
               for x, p, plan in zip(xs, pads, plans, strict=True))
    return ys, (xs, w)


def _levels_bwd(pads, precision, preferred_element_type, plans, geos, level_dw, res, gs):
    xs, w = res
    args = (precision, preferred_element_type)
    dxs = tuple(input_grad_form(plan.dx, x, w, g, (1, 1), p, (1, 1), *args)
                for x, g, p, plan in zip(xs, gs, pads, plans, strict=True))
    # Asked here, where a gradient is taken: inference never times the weight gradient.
    form = level_dw(geos)
    if form not in LEVEL_DW_FORMS:
        raise ValueError(f"level_dw {form!r} for {geos}: not one of {LEVEL_DW_FORMS}")
    if form == "wino":
        dw = winograd.weight_grad_levels(xs, gs, pads, precision).astype(w.dtype)
    else:
        dw = sum(weight_grad_form(plan.dw, x, w, g, (1, 1), p, (1, 1), *args)
                 for x, g, p, plan in zip(xs, gs, pads, plans, strict=True))
    return dxs, dw


_levels_core.defvjp(_levels_fwd, _levels_bwd)


def conv_levels_planned(lhss: Sequence[jax.Array], rhs: jax.Array,
                        window_strides: Sequence[int], padding: str | Sequence[tuple[int, int]],
                        *, dimension_numbers: Any = None, precision: Any = None,
                        preferred_element_type: Any = None, planner: Planner,
                        level_dw: LevelPlanner, name: str = "auto") -> list[jax.Array]:
    """One convolution (the kernel rhs) of several inputs, a detection head's layer over the
    pyramid levels -> one output per input. Each input's forward and input gradient run as
    `planner` says for its geometry (as `conv_general_dilated_planned`); for a 3x3 stride-1
    kernel the weight gradient, a sum over the inputs, as `level_dw(geometries)` says when a
    gradient is taken: "each" (every input's own form, summed) or "wino"
    (winograd.weight_grad_levels: 16 products over the tiles of all inputs and one kernel
    transform instead of a product set, a transform and a sum term per input)."""
    args = (window_strides, padding, None, None, dimension_numbers, 1, 1, precision,
            preferred_element_type)
    checked = [_checked(x, rhs, *args, name) for x in lhss]
    strides, dilation, _, precision, pet, _ = checked[0]
    if len(lhss) < 2 or not winograd.applies(rhs.shape[:2], strides, dilation):
        return [conv_general_dilated_planned(x, rhs, *args, planner=planner, name=name)
                for x in lhss]
    geos = tuple(c[5] for c in checked)
    plans = tuple(Plan(*planner(g)) for g in geos)
    for plan, g in zip(plans, geos, strict=True):
        _check_plan(plan, g, strides, dilation, rhs.shape[:2])
    pads = tuple(c[2] for c in checked)
    return list(_levels_core(tuple(lhss), rhs, pads, precision, pet, plans, geos, level_dw))

def conv_general_dilated_matmul_wgrad(*args: Any, wgrad: str = "auto", **kw: Any) -> jax.Array:
    """conv_impl "matmul_wgrad": lax's forward and input gradient, the weight gradient as
    products where `wgrad` says: "matmul" always, "xla" never (XLA's own), "auto" where it
    was measured faster (`use_matmul_wgrad`). `functools.partial(..., wgrad="matmul")`
    forces the matmuls."""
    return conv_general_dilated_planned(*args, planner=wgrad_plan(wgrad),
                                        name="matmul_wgrad", **kw)


conv_general_dilated_matmul = functools.partial(conv_general_dilated_planned,
                                                planner=matmul_plan, name="matmul")
conv_general_dilated_measured = functools.partial(conv_general_dilated_planned,
                                                  planner=measured_plan, name="auto")

CONV_GENERAL_DILATED: dict[str, ConvGeneralDilated] = {
    "xla": lax.conv_general_dilated,
    "matmul_wgrad": conv_general_dilated_matmul_wgrad,
    "matmul": conv_general_dilated_matmul,
    "measured": conv_general_dilated_measured,
}


def resolve_conv_impl(impl: str) -> str:
    """For the default backend: "auto" -> "tuned" on CPU (the forms measured fastest on this
    machine, models/conv_tuner.py), "rule" -> "measured" on CPU (the fitted rule alone);
    both "xla" elsewhere."""
    if impl in ("auto", "rule"):
        if jax.default_backend() != "cpu":
            return "xla"
        return "tuned" if impl == "auto" else "measured"
    return impl


def conv_general_dilated_for(impl: str) -> ConvGeneralDilated:
    """The callable `model.conv_impl` names ("xla", "matmul_wgrad", "matmul", "rule"); the
    tuned forms of "auto" are conv_tuner.conv_general_dilated_for's."""
    name = resolve_conv_impl(impl)
    if name not in CONV_GENERAL_DILATED:
        raise ValueError(f"conv_impl={impl!r}; valid: {[*CONV_GENERAL_DILATED, 'auto', 'rule']}"
                         " (auto: models/conv_tuner.conv_general_dilated_for)")
    return CONV_GENERAL_DILATED[name]


def _measured_rule(g: Geometry) -> Plan:
    """Per pass, the form that measured fastest for geometries like this one (float32,
    `bench_model.py --layers`, every shape of ResNet-18/50 DistinaNet at 320x1024 batch 1 and
    160x512 batch 8, on the 2-core AVX2 EPYC of docs/machines.md). XLA's 1x1 convolution
    and its weight-gradient convolution are slow there; its k x k forward and input gradient
    are fast except for many channels on few rows and for strided ones."""
    if g.kernel_hw == (1, 1):  # one plain product in every pass: 1.1-3.7x fwd/dx, 2.5-16x dw
        return Plan("im2col", "im2col", "im2col")
    if g.cin <= IM2COL_MAX_CIN:
        # The stem on RGB: lax's forward and input gradient, and its strided weight gradient
        # at stride 1 after space-to-depth (21.8 ms against 92-135 ms in every other form,
        # with the train step's convolutions on XLA's own kernels: --xla-ynnpack auto;
        # on YNNPACK it is 155 ms, docs/performance.md "The stem's weight gradient").
        # CBAM's 2-channel 7x7 (stride 1): lax's throughout.
        return Plan("xla", "xla", "s2d") if g.strides != (1, 1) else XLA_PLAN
    strided = g.strides != (1, 1)
    n = g.rows
    # An output map smaller than the kernel (P7 at 160x512: 2x4) sends XLA's forward and
    # input gradient down a slow path: 10-15x the per-tap products at batch 8.
    tiny = min(g.out_hw) < min(g.kernel_hw)
    fwd = "taps" if tiny or (strided and n >= 80) or g.cin >= 512 else "xla"
    dx = "taps" if tiny or (strided and g.cin >= 128) or g.cin >= 512 else "xla"
    # Few rows: one long-K product; many rows: one product per tap (1.3-2.2x XLA's); few
    # output channels at stride 1 (the heads' 256 -> 9 / 36 output layers): one product over
    # the shifts of the output gradient, 2-3.6x the taps (4.1 / 14.9 ms and 9.3 / 20.1 ms at
    # P3; 72 channels there lose, 39.5 / 25.6).
    dw = "im2col" if n <= 400 else "gcol" if not strided and g.cout <= 36 else "taps"
    # Inference runs the training forward (no Plan.infer). Product forwards for inference
    # were the rule from 2026-12-19 until a benchmark flaw was found: measured in a process
    # whose glibc handed every freed buffer straight back to the OS, they looked 4-18 %
    # faster. With glibc's defaults (train.py's, predict's) lax's forward is 4-21 % faster
    # in the whole model (ResNet-18/50 at 320x1024, ResNet-18 at 160x512 batch 8; A/B in
    # one process, docs/performance.md, "The benchmark's allocator").
    return Plan(fwd, dx, dw)
