"""Model helpers of several test files (test_distinanet, test_resnet, test_models_layers,
test_heads, test_export, and conftest's `tiny_models`): traced whole-model shapes, and the
small model with distance uncertainty that is initialised and run once."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax.traverse_util import flatten_dict

from distinajax.config import ModelConfig
from distinajax.models import build_model

KEY = jax.random.key(16)
CANVAS = (64, 128)
TINY = dict(depth=18, fpn_channels=32, head_channels=32)
CHANNELS = {"basic": (128, 256, 512), "bottleneck": (512, 1024, 2048)}  # C3, C4, C5


def shapes(config: ModelConfig, canvas: tuple[int, int] = CANVAS, batch: int = 2,
           capture_fpn: bool = False):
    """(outputs, variables) as ShapeDtypeStructs, traced only."""
    model = build_model(config)
    capture = (lambda mdl, _: mdl.name == "fpn") if capture_fpn else False
    return jax.eval_shape(
        lambda k: model.init_with_output(
            k, jnp.zeros((batch, *canvas, 3)), train=False, capture_intermediates=capture
        ),
        KEY,
    )


def flat(tree) -> dict[str, object]:
    return {"/".join(k): v for k, v in flatten_dict(tree).items()}


# ------------------------------------------------- model.distance_uncertainty, run at CANVAS

SIGMA_TINY = dict(depth=18, norm="group", group_norm_groups=8, backbone_width=16,
                  distance_head="base", fpn_channels=16, head_channels=16, head_convs=1,
                  levels=(3, 4))


def init_and_apply(cfg: ModelConfig):
    """(variables, outputs) of `cfg`'s model initialised and applied on one random image."""
    model = build_model(cfg)
    x = jnp.asarray(np.random.default_rng(0).normal(size=(1, *CANVAS, 3)), jnp.float32)
    variables = jax.jit(lambda k: model.init(k, x))(jax.random.key(16))
    return variables, jax.jit(lambda v: model.apply(v, x))(variables)
