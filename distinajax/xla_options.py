"""XLA compiler options per compiled program: the CPU scheduler (`memory.xla_scheduler_options`)
and which library runs the CPU backend's convolutions, products and reductions.

jaxlib's CPU backend hands convolutions, dot products and reductions to YNNPACK by default
(`xla_cpu_experimental_ynn_fusion_type` lists what goes there). With that option empty the
same HLO runs on XLA's own thunks (Eigen); "LIBRARY_FUSION_TYPE_DOT,LIBRARY_FUSION_TYPE_REDUCE"
keeps products and reductions on YNNPACK and sends only the convolutions to XLA's own.
Measured on the 2-core AVX2 EPYC of docs/performance.md, one process, the programs compiled
side by side and timed alternately (sections "YNNPACK or XLA's own kernels" and "The stem's
weight gradient"):

  inference forward, auto conv_impl   ResNet-18 320x1024 b1  0.971 -> 0.868 s (-11 %)
    (YNNPACK -> none)                 ResNet-50 320x1024 b1  1.572 -> 1.341 s (-15 %)
                                      ResNet-18 160x512 b8   2.384 -> 1.978 s (-17 %)
  train step, auto conv_impl          ResNet-18 320x1024 b1  3.587 -> 3.359 s (-6 %, 16 rounds)
    (YNNPACK -> convolutions off,     ResNet-50 320x1024 b1  see the section
     with the stem's weight gradient  ResNet-18 160x512 b8   see the section
     as conv_impl's "s2d")

Outputs agree to float32 round-off. So `--xla-ynnpack auto` (distinajax.runtime) compiles
programs that take no gradient (the evaluation step, predict's forward, the loader of
exported models) without YNNPACK, and the train step with its convolutions on XLA's own
kernels. "on" (XLA's default for every program) and "off" (no YNNPACK anywhere) force one
choice.

The option is experimental in XLA and may be renamed. Whether this jaxlib accepts each value
is probed once per process: "auto" falls back to XLA's default where it does not (logged),
"off" raises an error that says so.
"""

from __future__ import annotations

import functools
import logging
from typing import Any

from distinajax.memory import xla_scheduler_options

YNN_OPTION = "xla_cpu_experimental_ynn_fusion_type"
# --xla-ynnpack (distinajax.runtime.RuntimeOptions.xla_ynnpack)
YNNPACK_CHOICES = ("auto", "on", "off")
PROGRAMS = ("train", "inference")
# The value per program: nothing on YNNPACK, or everything but the convolutions.
NONE = ""
CONVOLUTIONS_OFF = "LIBRARY_FUSION_TYPE_DOT,LIBRARY_FUSION_TYPE_REDUCE"
AUTO = {"inference": NONE, "train": CONVOLUTIONS_OFF}

log = logging.getLogger(__name__)


@functools.cache
def ynn_option_supported(value: str = NONE) -> bool:
    """Whether this jaxlib's CPU compiler accepts `YNN_OPTION=value` (one tiny compile,
    cached per value)."""
    import jax
    import jax.numpy as jnp

    try:
        jax.jit(lambda x: x + 1).lower(jnp.zeros((1,), jnp.float32)).compile(
            compiler_options={YNN_OPTION: value})
    except Exception as e:  # noqa: BLE001 - jaxlib raises a plain XlaRuntimeError/ValueError
        log.info("this jaxlib's CPU compiler has no %s (%s): XLA's default libraries",
                 YNN_OPTION, str(e).splitlines()[0][:200])
        return False
    return True


def ynnpack_options(choice: str, program: str, backend: str | None = None
                    ) -> dict[str, Any] | None:
    """Compiler options that keep `program` ("train" | "inference") off YNNPACK where
    `choice` (YNNPACK_CHOICES) says so: "off" none of it, "auto" AUTO[program]. None where
    XLA's default stands (choice "on", a backend other than CPU, or a jaxlib without the
    option under "auto"). backend: jax.default_backend() when not given."""
    if choice not in YNNPACK_CHOICES:
        raise ValueError(f"xla_ynnpack={choice!r}; valid: {list(YNNPACK_CHOICES)}")
    if program not in PROGRAMS:
        raise ValueError(f"program={program!r}; valid: {list(PROGRAMS)}")
    if backend is None:
        import jax

        backend = jax.default_backend()
    if backend != "cpu" or choice == "on":
        return None
    value = NONE if choice == "off" else AUTO[program]
    if not ynn_option_supported(value):
        if choice == "off":
            import jax

            raise ValueError(
                f"--xla-ynnpack 'off', but this jaxlib ({jax.__version__}) has no CPU "
                f"compiler option {YNN_OPTION}: pass --xla-ynnpack 'auto' or 'on'")
        return None
    return {YNN_OPTION: value}


def compiler_options(scheduler: str = "auto", ynnpack: str = "auto", program: str = "train",
                     backend: str | None = None) -> dict[str, Any] | None:
    """Every XLA compiler option of one program (for `jax.jit(compiler_options=...)`):
    the scheduler `--xla-scheduler` names and the library choice of `--xla-ynnpack`
    (`distinajax.runtime.RuntimeOptions.compiler_options` passes a process's choices).
    None when there is nothing to set."""
    out = {**(xla_scheduler_options(scheduler, backend) or {}),
           **(ynnpack_options(ynnpack, program, backend) or {})}
    return out or None
