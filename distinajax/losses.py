"""Loss functions, kept apart from the modules: a loss is swapped by passing a function.

Distance losses are elementwise `(pred, target) -> loss`, with the same shape as `pred`.
`DISTANCE_LOSSES` maps config names to them; `resolve_distance_loss` also takes any callable
or an import path `"package.module:function"`.

With `model.distance_uncertainty` laplace|gaussian the distance term is instead the negative
log-likelihood of the target under the predicted distribution (`DISTANCE_NLLS`, elementwise
`(pred, target, log_scale) -> loss`), weighted by the same gamma (`loss.distance_weight`).
"""

from __future__ import annotations

import functools
import importlib
import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import optax

from distinajax.config import SIGMA_CLAMP, ConfigError

DistanceLoss = Callable[[jax.Array, jax.Array], jax.Array]
DistanceNLL = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]

# The predicted log-scale is clamped to [log 0.1 m, log 150 m] in the loss and in the decode
# (so sigma means the same in both). Below 0.1 m a scale is finer than KITTI's labels are
# accurate, and the NLL's gradient grows as 1/b (1/s^2): the floor bounds it at 10x (100x) the
# plain L1 (L2) gradient, so one lucky near-exact anchor cannot blow up a step. 150 m is above
# every KITTI distance (labels end near 90 m): a wider scale only says "no idea". Outside the
# range the gradient w.r.t. the log-scale is 0 (a hard clip); the head starts at
# log(model.distance_sigma_init), inside it.
LOG_SCALE_MIN, LOG_SCALE_MAX = (math.log(s) for s in SIGMA_CLAMP)  # 0.1 m, 150 m


def clamp_log_scale(log_scale: jax.Array) -> jax.Array:
    """log-scale (log metres), any shape -> clipped to [LOG_SCALE_MIN, LOG_SCALE_MAX]."""
    return jnp.clip(log_scale, LOG_SCALE_MIN, LOG_SCALE_MAX)


def sigma_from_log_scale(log_scale: jax.Array) -> jax.Array:
    """log-scale -> sigma in metres (b for Laplace, s for Gaussian), after the clamp."""
    return jnp.exp(clamp_log_scale(log_scale))


def laplace_nll(pred: jax.Array, target: jax.Array, log_scale: jax.Array) -> jax.Array:
    """|d - d*| / b + log b, b = exp(clamped log_scale); the constant log 2 is dropped.
    Its gradient w.r.t. log b, 1 - |d - d*| / b, is 0 at b = |d - d*|."""
    s = clamp_log_scale(log_scale)
    return jnp.abs(pred - target) * jnp.exp(-s) + s


def gaussian_nll(pred: jax.Array, target: jax.Array, log_scale: jax.Array) -> jax.Array:
    """(d - d*)^2 / (2 s^2) + log s, s = exp(clamped log_scale); the constant
    0.5 log(2 pi) is dropped. Its gradient w.r.t. log s, 1 - (d - d*)^2 / s^2, is 0 at
    s^2 = (d - d*)^2."""
    s = clamp_log_scale(log_scale)
    return 0.5 * jnp.square(pred - target) * jnp.exp(-2.0 * s) + s


DISTANCE_NLLS: dict[str, DistanceNLL] = {"laplace": laplace_nll, "gaussian": gaussian_nll}


def l1_loss(pred: jax.Array, target: jax.Array) -> jax.Array:
    return jnp.abs(pred - target)


def l2_loss(pred: jax.Array, target: jax.Array) -> jax.Array:
    """Squared error, as torch's nn.MSELoss (optax.l2_loss is half of this)."""
    return optax.squared_error(pred, target)


def smooth_l1_loss(pred: jax.Array, target: jax.Array, beta: float = 1.0) -> jax.Array:
    """0.5 e^2 / beta for |e| < beta, else |e| - 0.5 beta (torch's SmoothL1Loss)."""
    return optax.huber_loss(pred, target, delta=beta) / beta


def huber_loss(pred: jax.Array, target: jax.Array, delta: float = 0.5) -> jax.Array:
    """0.5 e^2 for |e| <= delta, else delta (|e| - 0.5 delta) (torch's HuberLoss)."""
    return optax.huber_loss(pred, target, delta=delta)


def log_cosh_loss(pred: jax.Array, target: jax.Array) -> jax.Array:
    """log(cosh(e)), computed as logaddexp(e, -e) - log 2: finite for any e."""
    return optax.log_cosh(pred, target)


DISTANCE_LOSSES: dict[str, DistanceLoss] = {
    "l1": l1_loss,
    "l2": l2_loss,
    "smoothl1": smooth_l1_loss,
    "huber": huber_loss,
    "logcosh": log_cosh_loss,
}


# loss.distance_loss of a run given a function that no import path reaches (a lambda, a
# local function, one defined in __main__ or a notebook): recorded as this prefix + its name.
UNIMPORTABLE = "unimportable:"


def _import_loss_module(name: str) -> Any:
    """The module of a "module:function" loss. The presets' experiments were importable as
    `configs.experiments...` from a checkout before they moved into the package as
    `distinajax.configs...`: a run folder that names the old path still loads."""
    try:
        return importlib.import_module(name)
    except ImportError:
        if not name.startswith("configs."):
            raise
        return importlib.import_module(f"distinajax.{name}")


def distance_loss_path(fn: str | DistanceLoss) -> str:
    """What config.json records for `train_and_evaluate(distance_loss=fn)`: a name as it is,
    a function as "module:qualname" when that import path gives the same function back
    (so `--resume` and `evaluate.py` rebuild the same loss), else UNIMPORTABLE + its name."""
    if isinstance(fn, str):
        return fn
    module, qual = getattr(fn, "__module__", None), getattr(fn, "__qualname__", None)
    if module and qual and module != "__main__" and "<" not in qual and "." not in qual:
        try:
            if getattr(importlib.import_module(module), qual) is fn:
                return f"{module}:{qual}"
        except (ImportError, AttributeError):
            pass
    return UNIMPORTABLE + str(qual or repr(fn))


def resolve_distance_loss(
    loss: str | DistanceLoss, *, huber_delta: float = 0.5, smoothl1_beta: float = 1.0
) -> DistanceLoss:
    """A name from DISTANCE_LOSSES, an import path "pkg.mod:fn", or a callable."""
    if callable(loss):
        return loss
    if loss == "huber":
        return functools.partial(huber_loss, delta=huber_delta)
    if loss == "smoothl1":
        return functools.partial(smooth_l1_loss, beta=smoothl1_beta)
    if loss in DISTANCE_LOSSES:
        return DISTANCE_LOSSES[loss]
    if loss.startswith(UNIMPORTABLE):
        raise ConfigError(
            f"loss.distance_loss={loss!r}: this run was trained with a distance loss passed "
            "as a Python function that no import path reaches, so it cannot be rebuilt from "
            "config.json; pass it again (train_and_evaluate(None, workdir, resume=True, "
            "distance_loss=fn)), or define it in an importable module and record "
            "'module:function'")
    if ":" in loss:
        module_name, attr = loss.split(":", 1)
        try:
            fn = getattr(_import_loss_module(module_name), attr)
        except (ImportError, AttributeError) as e:
            raise ConfigError(f"loss.distance_loss={loss!r} cannot be imported ({e}); check "
                              "the module is on PYTHONPATH and defines the function") from e
        if not callable(fn):
            raise ConfigError(f"loss.distance_loss={loss!r} is not callable")
        return fn
    raise ConfigError(
        f"unknown distance loss {loss!r}; valid: {sorted(DISTANCE_LOSSES)} or 'module:function'"
    )


def focal_loss(
    logits: jax.Array, targets: jax.Array, alpha: float = 0.25, gamma: float = 2.0
) -> jax.Array:
    """Elementwise sigmoid focal loss from logits; targets in {0, 1}, same shape."""
    return optax.sigmoid_focal_loss(logits, targets, alpha=alpha, gamma=gamma)


def detection_loss(
    outputs: dict[str, jax.Array],
    targets: dict[str, jax.Array],
    *,
    distance_loss: DistanceLoss = huber_loss,
    distance_weight: float = 1.0,
    focal_alpha: float = 0.25,
    focal_gamma: float = 2.0,
    box_beta: float = 1.0 / 9.0,
    distance_nll: DistanceNLL | None = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The DistinaNet loss L_cls + L_box + gamma * L_dist over a batch.

    outputs: cls_logits [B, A, K], box_deltas [B, A, 4], distance [B, A] (absent for a model
    without a distance head, `model.variant=retinanet`: the distance term is then exactly 0
    and the total is L_cls + L_box).
    targets: labels [B, A] (class id, -1 background, -2 ignore), box [B, A, 4], distance [B, A].
    Per image: focal loss summed over non-ignored anchors and classes / max(1, positives);
    smooth-L1 (beta 1/9) on encoded deltas averaged over positives x 4 (0 without positives);
    the distance loss averaged over positives. Batch: cls and box averaged over images, the
    distance over images that have positives. An image without objects gives box and
    distance terms of exactly 0.
    With `distance_nll` (DISTANCE_NLLS) the outputs must hold distance_log_scale [B, A] and
    the distance term is that NLL in place of `distance_loss`, averaged the same way.
    """
    logits = outputs["cls_logits"].astype(jnp.float32)
    labels = targets["labels"]
    num_classes = logits.shape[-1]
    pos = labels >= 0  # [B, A]
    valid = labels != -2
    num_pos = jnp.sum(pos, axis=1).astype(jnp.float32)  # [B]
    denom = jnp.maximum(num_pos, 1.0)

    onehot = jax.nn.one_hot(jnp.where(pos, labels, 0), num_classes) * pos[..., None]
    fl = focal_loss(logits, onehot, focal_alpha, focal_gamma)
    cls_per_image = jnp.sum(fl * valid[..., None], axis=(1, 2)) / denom

    posf = pos.astype(jnp.float32)
    box_err = smooth_l1_loss(outputs["box_deltas"].astype(jnp.float32), targets["box"], box_beta)
    box_per_image = jnp.sum(box_err * posf[..., None], axis=(1, 2)) / (4.0 * denom)

    cls = jnp.mean(cls_per_image)
    box = jnp.mean(box_per_image)
    if "distance" in outputs:
        # Non-positive anchors get a harmless (1, 1) pair so that a user's loss (e.g. a log)
        # cannot produce NaN there: a NaN times a zero weight would still poison the gradient.
        pred_d = jnp.where(pos, outputs["distance"].astype(jnp.float32), 1.0)
        tgt_d = jnp.where(pos, targets["distance"], 1.0)
        has_scale = "distance_log_scale" in outputs
        if has_scale != (distance_nll is not None):
            raise ValueError(
                "the model predicts a distance log-scale but the loss has no distance_nll"
                if has_scale else "distance_nll is set but the outputs have no "
                "distance_log_scale; build both from one config (make_detection_loss("
                "loss_cfg, uncertainty=config.model.distance_uncertainty))")
        if distance_nll is not None:
            log_s = jnp.where(pos, outputs["distance_log_scale"].astype(jnp.float32), 0.0)
            dist_err = distance_nll(pred_d, tgt_d, log_s)
        else:
            dist_err = distance_loss(pred_d, tgt_d)
        dist_per_image = jnp.sum(dist_err * posf, axis=1) / denom
        has_pos = (num_pos > 0).astype(jnp.float32)
        dist = jnp.sum(dist_per_image * has_pos) / jnp.maximum(jnp.sum(has_pos), 1.0)
        total = cls + box + distance_weight * dist
    else:  # no distance head: no distance term, reported as 0
        dist = jnp.zeros((), jnp.float32)
        total = cls + box
    terms = {"loss": total, "cls": cls, "box": box, "distance": dist,
             "num_pos": jnp.mean(num_pos)}
    return total, terms


def make_detection_loss(
    loss_cfg, distance_loss: str | DistanceLoss | None = None, *, uncertainty: str = "none"
):
    """Binds a LossConfig (and optionally a distance-loss override) into `detection_loss`.
    `uncertainty` (model.distance_uncertainty): "none", or a DISTANCE_NLLS name whose NLL
    then replaces the distance loss (which is still resolved, so a bad name fails early)."""
    if uncertainty != "none" and uncertainty not in DISTANCE_NLLS:
        raise ConfigError(f"model.distance_uncertainty={uncertainty!r} is not valid; choose "
                          f"one of {['none', *DISTANCE_NLLS]}")
    fn = resolve_distance_loss(
        distance_loss if distance_loss is not None else loss_cfg.distance_loss,
        huber_delta=loss_cfg.huber_delta,
        smoothl1_beta=loss_cfg.smoothl1_beta,
    )
    return functools.partial(
        detection_loss,
        distance_loss=fn,
        distance_weight=loss_cfg.distance_weight,
        focal_alpha=loss_cfg.focal_alpha,
        focal_gamma=loss_cfg.focal_gamma,
        box_beta=loss_cfg.box_beta,
        distance_nll=DISTANCE_NLLS.get(uncertainty),
    )
