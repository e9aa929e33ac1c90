"""DistinaNet, DistinaNet-BBoxExt and plain RetinaNet: ResNet + FPN + classification, box and
(but for RetinaNet) distance heads."""

from __future__ import annotations

import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from distinajax.config import ModelConfig
from distinajax.models.conv_impl import resolve_conv_impl
from distinajax.models.fpn import FPN
from distinajax.models.heads import ClassificationHead, RegressionHead, make_distance_head
from distinajax.models.resnet import ResNet

COMPUTE_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}


class RowEmbedding(nn.Module):
    """features [B, H, W, C] of one level -> the same plus e(row) [H, C], a learned function
    of each row's centre in the image (`model.distance_position=row`).

    The row's centre r in [-1, 1] (top to bottom of the input, at the level's stride) goes
    through `frequencies` sines and cosines and a dense layer whose kernel starts at zero,
    so the head starts as without it. One per level: with `distance_level_factor` the head
    predicts distance in each level's own unit, so the same row means another output.
    """

    channels: int
    stride: int
    frequencies: int = 4
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, image_height: int) -> jax.Array:
        rows = (jnp.arange(x.shape[1], dtype=jnp.float32) + 0.5) * self.stride
        r = 2.0 * rows / image_height - 1.0  # [H]
        k = jnp.pi * jnp.arange(1, self.frequencies + 1, dtype=jnp.float32)
        feats = jnp.concatenate(
            [r[:, None], jnp.sin(r[:, None] * k), jnp.cos(r[:, None] * k)], axis=-1)
        e = nn.Dense(self.channels, kernel_init=nn.initializers.zeros, name="dense")(feats)
        return x + e.astype(x.dtype)[None, :, None, :]


class DistinaNet(nn.Module):
    """images [B, H, W, 3] (normalised) -> dict of per-anchor outputs over the chosen levels:

    cls_logits [B, N, K], box_deltas [B, N, 4], distance [B, N] (metres), all float32, and
    with `model.distance_uncertainty` laplace|gaussian distance_log_scale [B, N] (log metres,
    unclamped: losses.clamp_log_scale bounds it; a sixth box channel for BBoxExt),
    N = sum over levels of H_l * W_l * A, ordered level (lowest first), position, anchor.
    Variant `bboxext` has no distance head: its box head emits 5 values per anchor
    `[tx, ty, tw, th, d]`, split here into `box_deltas` and `distance`.
    Variant `retinanet` (the paper's gamma = 0 row) has no distance head and returns no
    `distance` at all: losses, steps and evaluation treat the absent key as "no distance"
    (distance loss 0, distance metrics None), and its parameter tree is the reference
    RetinaNet's (backbone, fpn, classification, regression).
    `config.distance_level_factor` f multiplies level l's distances by f ** (levels[0] - l)
    (and adds its log to the log-scale): one convention for every variant.
    `config.conv_impl` ("auto" resolved here, at trace time, for the default backend) is
    passed to every submodule as its `conv_impl` field.
    """

    config: ModelConfig
    num_anchors: int = 9

    @nn.compact
    def __call__(self, images: jax.Array, train: bool = False) -> dict[str, jax.Array]:
        cfg = self.config
        dtype = COMPUTE_DTYPES[cfg.dtype]
        impl = resolve_conv_impl(cfg.conv_impl)
        remat_heads = cfg.remat in ("heads", "all")
        # nn.remat keeps each module's name: the parameter tree is the same either way.
        cls_cls = nn.remat(ClassificationHead) if remat_heads else ClassificationHead
        box_cls = nn.remat(RegressionHead) if remat_heads else RegressionHead
        feats = ResNet(
            depth=cfg.depth,
            norm_kind=cfg.norm,
            trainable_affine=cfg.train_norm_affine,
            groups=cfg.group_norm_groups,
            zero_init_residual=cfg.zero_init_residual,
            dtype=dtype,
            conv_impl=impl,
            remat=cfg.remat in ("backbone", "all"),
            width=cfg.backbone_width,
            name="backbone",
        )(images, train)
        pyramid = FPN(cfg.levels, cfg.fpn_channels, dtype, impl, name="fpn")(feats)
        a, ch, depth = self.num_anchors, cfg.head_channels, cfg.head_convs
        cls_head = cls_cls(
            a, cfg.num_classes, ch, depth, cfg.prior_prob, dtype, impl, name="classification"
        )
        uncertain = has_uncertainty(cfg)
        log_scale_init = math.log(cfg.distance_sigma_init) if uncertain else None
        box_outputs = (6 if uncertain else 5) if cfg.variant == "bboxext" else 4
        box_head = box_cls(
            a, box_outputs, ch, depth, cfg.distance_bias_init, dtype, impl,
            log_scale_init or 0.0, name="regression",
        )
        dist_head = None
        if cfg.variant == "distinanet":
            dist_head = make_distance_head(
                cfg.distance_head, a, channels=ch, norm_kind=cfg.norm,
                bias_init=cfg.distance_bias_init, dtype=dtype, conv_impl=impl,
                log_scale_init=log_scale_init, output_scale=cfg.distance_output_scale,
                name="distance", remat=remat_heads,
            )
        keys = list(pyramid)
        levels = [pyramid[k] for k in keys]
        # Each head sees every level at once (heads.py): shared weights, one call.
        cls = cls_head(levels)
        regs = box_head(levels)
        box = [reg[..., :4] for reg in regs]
        outs: list = [None] * len(keys)  # per level: distance, log-scale or None
        if cfg.variant == "bboxext":
            outs = [(reg[..., 4], reg[..., 5] if uncertain else None) for reg in regs]
        elif dist_head is not None:
            if cfg.distance_position == "row":
                levels = [RowEmbedding(p.shape[-1], 2 ** int(k[1:]), dtype=dtype,
                                       name=f"distance_position_{k}")(p, images.shape[1])
                          for k, p in zip(keys, levels, strict=True)]
            outs = [d if uncertain else (d, None) for d in dist_head(levels, train)]
        dist, log_scale = [], []
        for key, out in zip(keys, outs, strict=True):
            if out is None:
                continue
            d, s = out
            d = d.astype(jnp.float32)
            if cfg.distance_level_factor != 1.0:  # the paper's program stays as it was
                lf = cfg.distance_level_factor ** (cfg.levels[0] - int(key[1:]))
                d = d * lf
                s = None if s is None else s.astype(jnp.float32) + math.log(lf)
            dist.append(d)
            if s is not None:
                log_scale.append(s.astype(jnp.float32))
        out = {
            "cls_logits": jnp.concatenate(cls, axis=1),
            "box_deltas": jnp.concatenate(box, axis=1),
        }
        if dist:
            out["distance"] = jnp.concatenate(dist, axis=1)
        if log_scale:
            out["distance_log_scale"] = jnp.concatenate(log_scale, axis=1)
        return out


def has_distance(config: ModelConfig) -> bool:
    """Whether the variant predicts distances (every variant but `retinanet`)."""
    return config.variant != "retinanet"


def has_uncertainty(config: ModelConfig) -> bool:
    """Whether the distance head also predicts a log-scale (`model.distance_uncertainty`)."""
    return has_distance(config) and config.distance_uncertainty != "none"


def build_model(config: ModelConfig, num_anchors: int = 9) -> DistinaNet:
    return DistinaNet(config=config, num_anchors=num_anchors)


def init_variables(
    model: DistinaNet, rng: jax.Array, canvas: tuple[int, int], batch: int = 1
) -> dict:
    """Initialises parameters (and batch_stats) under jit: one compile, no eager op storm."""
    dummy = jnp.zeros((batch, *canvas, 3), jnp.float32)
    return jax.jit(lambda r: model.init(r, dummy, train=False))(rng)
