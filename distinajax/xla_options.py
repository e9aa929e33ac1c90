"""XLA compiler options per compiled program: the CPU scheduler (`memory.xla_scheduler_options`)
and which library runs the CPU backend's convolutions, products and reductions.

jaxlib's CPU backend hands convolutions, dot products and reductions to YNNPACK by default
(`xla_cpu_experimental_ynn_fusion_type`). With that option empty the same HLO runs on XLA's
own thunks (Eigen). Measured on the 2-core AVX2 EPYC of docs/performance.md (section
"YNNPACK or XLA's own kernels"), one process, the two programs compiled side by side and timed
alternately:

  inference forward, auto conv_impl   ResNet-18 320x1024 b1  0.971 -> 0.868 s (-11 %)
                                      ResNet-50 320x1024 b1  1.572 -> 1.341 s (-15 %)
                                      ResNet-18 160x512 b8   2.384 -> 1.978 s (-17 %)
  train step, auto conv_impl          ResNet-18 320x1024 b1  3.075 / 3.117 s (12 rounds)
                                      ResNet-50 320x1024 b1  5.201 / 5.320 s
                                      ResNet-18 160x512 b8   6.983 / 6.639 s
                                      ResNet-50 160x512 b8  10.008 / 10.596 s

Outputs agree to float32 round-off (5.7e-6 of the largest). So `train.xla_ynnpack="auto"`
compiles programs that take no gradient (the evaluation step, predict's forward, the
loader of exported models) without YNNPACK and the train step with it (XLA's default,
where no consistent difference was measured). "on" and "off" force one choice for every
program.

The option is experimental in XLA and may be renamed. Whether this jaxlib accepts it is
probed once per process: "auto" falls back to XLA's default where it does not (logged), "off"
raises an error that says so.
"""

from __future__ import annotations

import functools
import logging
from typing import Any

from distinajax.config import XLA_YNNPACK as YNNPACK_CHOICES
from distinajax.memory import xla_scheduler_options

YNN_OPTION = "xla_cpu_experimental_ynn_fusion_type"
PROGRAMS = ("train", "inference")

log = logging.getLogger(__name__)


@functools.cache
def ynn_option_supported() -> bool:
    """Whether this jaxlib's CPU compiler accepts `YNN_OPTION` (one tiny compile, cached)."""
    import jax
    import jax.numpy as jnp

    try:
        jax.jit(lambda x: x + 1).lower(jnp.zeros((1,), jnp.float32)).compile(
            compiler_options={YNN_OPTION: ""})
    except Exception as e:  # noqa: BLE001 - jaxlib raises a plain XlaRuntimeError/ValueError
        log.info("this jaxlib's CPU compiler has no %s (%s): XLA's default libraries",
                 YNN_OPTION, str(e).splitlines()[0][:200])
        return False
    return True


def ynnpack_options(choice: str, program: str, backend: str | None = None
                    ) -> dict[str, Any] | None:
    """Compiler options that keep `program` ("train" | "inference") off YNNPACK where
    `choice` (YNNPACK_CHOICES) says so; None where XLA's default stands (choice "on", "auto"
    for the train step, a backend other than CPU, or a jaxlib without the option under
    "auto"). backend: jax.default_backend() when not given."""
    if choice not in YNNPACK_CHOICES:
        raise ValueError(f"xla_ynnpack={choice!r}; valid: {list(YNNPACK_CHOICES)}")
    if program not in PROGRAMS:
        raise ValueError(f"program={program!r}; valid: {list(PROGRAMS)}")
    if backend is None:
        import jax

        backend = jax.default_backend()
    off = choice == "off" or (choice == "auto" and program == "inference")
    if backend != "cpu" or not off:
        return None
    if not ynn_option_supported():
        if choice == "off":
            import jax

            raise ValueError(
                f"train.xla_ynnpack='off', but this jaxlib ({jax.__version__}) has no CPU "
                f"compiler option {YNN_OPTION}: set train.xla_ynnpack to 'auto' or 'on'")
        return None
    return {YNN_OPTION: ""}


def compiler_options(scheduler: str = "auto", ynnpack: str = "auto", program: str = "train",
                     backend: str | None = None) -> dict[str, Any] | None:
    """Every XLA compiler option of one program (for `jax.jit(compiler_options=...)`):
    the scheduler `train.xla_scheduler` names and the library choice of `train.xla_ynnpack`.
    None when there is nothing to set."""
    out = {**(xla_scheduler_options(scheduler, backend) or {}),
           **(ynnpack_options(ynnpack, program, backend) or {})}
    return out or None
