"""DistinaNet, DistinaNet-BBoxExt and plain RetinaNet: ResNet + FPN + classification, box and
(but for RetinaNet) distance heads."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from distinajax.config import ModelConfig
from distinajax.models.fpn import FPN
from distinajax.models.heads import ClassificationHead, RegressionHead, make_distance_head
from distinajax.models.layers import conv_impl
from distinajax.models.resnet import ResNet

COMPUTE_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}


def resolve_conv_impl(impl: str) -> str:
    """"auto" -> the measured-faster implementation for the default backend."""
    if impl == "auto":
        return "matmul_wgrad" if jax.default_backend() == "cpu" else "xla"
    return impl


class DistinaNet(nn.Module):
    """images [B, H, W, 3] (normalised) -> dict of per-anchor outputs over the chosen levels:

    cls_logits [B, N, K], box_deltas [B, N, 4], distance [B, N] (metres), all float32,
    N = sum over levels of H_l * W_l * A, ordered level (lowest first), position, anchor.
    Variant `bboxext` has no distance head: its box head emits 5 values per anchor
    `[tx, ty, tw, th, d]`, split here into `box_deltas` and `distance`.
    Variant `retinanet` (the paper's gamma = 0 row) has no distance head and returns no
    `distance` at all: losses, steps and evaluation treat the absent key as "no distance"
    (distance loss 0, distance metrics None), and its parameter tree is the reference
    RetinaNet's (backbone, fpn, classification, regression).
    """

    config: ModelConfig
    num_anchors: int = 9

    def __call__(self, images: jax.Array, train: bool = False) -> dict[str, jax.Array]:
        with conv_impl(resolve_conv_impl(self.config.conv_impl)):  # every `conv` below
            return self.forward(images, train)

    @nn.compact
    def forward(self, images: jax.Array, train: bool = False) -> dict[str, jax.Array]:
        cfg = self.config
        dtype = COMPUTE_DTYPES[cfg.dtype]
        feats = ResNet(
            depth=cfg.depth,
            norm_kind=cfg.norm,
            trainable_affine=cfg.train_norm_affine,
            groups=cfg.group_norm_groups,
            zero_init_residual=cfg.zero_init_residual,
            dtype=dtype,
            name="backbone",
        )(images, train)
        pyramid = FPN(cfg.levels, cfg.fpn_channels, dtype, name="fpn")(feats)
        a, ch, depth = self.num_anchors, cfg.head_channels, cfg.head_convs
        cls_head = ClassificationHead(
            a, cfg.num_classes, ch, depth, cfg.prior_prob, dtype, name="classification"
        )
        box_outputs = 5 if cfg.variant == "bboxext" else 4
        box_head = RegressionHead(
            a, box_outputs, ch, depth, cfg.distance_bias_init, dtype, name="regression"
        )
        dist_head = None
        if cfg.variant == "distinanet":
            dist_head = make_distance_head(
                cfg.distance_head, a, channels=ch, norm_kind=cfg.norm,
                bias_init=cfg.distance_bias_init, dtype=dtype, name="distance",
            )
        cls, box, dist = [], [], []
        for key in pyramid:  # heads share weights across levels
            p = pyramid[key]
            cls.append(cls_head(p))
            reg = box_head(p)
            box.append(reg[..., :4])
            if cfg.variant == "bboxext":
                dist.append(reg[..., 4])
            elif dist_head is not None:
                dist.append(dist_head(p, train).astype(jnp.float32))
        out = {
            "cls_logits": jnp.concatenate(cls, axis=1),
            "box_deltas": jnp.concatenate(box, axis=1),
        }
        if dist:
            out["distance"] = jnp.concatenate(dist, axis=1)
        return out


def has_distance(config: ModelConfig) -> bool:
    """Whether the variant predicts distances (every variant but `retinanet`)."""
    return config.variant != "retinanet"


def build_model(config: ModelConfig, num_anchors: int = 9) -> DistinaNet:
    return DistinaNet(config=config, num_anchors=num_anchors)


def init_variables(
    model: DistinaNet, rng: jax.Array, canvas: tuple[int, int], batch: int = 1
) -> dict:
    """Initialises parameters (and batch_stats) under jit: one compile, no eager op storm."""
    dummy = jnp.zeros((batch, *canvas, 3), jnp.float32)
    return jax.jit(lambda r: model.init(r, dummy, train=False))(rng)
