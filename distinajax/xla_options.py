"""XLA compiler options per compiled program: the CPU scheduler (`memory.xla_scheduler_options`)
and which library runs the CPU backend's convolutions, products and reductions.

jaxlib's CPU backend hands convolutions, dot products and reductions to YNNPACK by default
(`xla_cpu_experimental_ynn_fusion_type` lists what goes there). With that option empty the
same HLO runs on XLA's own thunks (Eigen); "LIBRARY_FUSION_TYPE_DOT,LIBRARY_FUSION_TYPE_REDUCE"
keeps products and reductions on YNNPACK and sends only the convolutions to XLA's own.
Measured on the 2-core AVX2 EPYC of docs/machines.md, one process, the programs compiled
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

bfloat16 products run as bfloat16 x bfloat16 -> float32 only as YNNPACK's individual dots
("LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT"): in a "DOT" fusion, or off YNNPACK, XLA converts both
operands to float32 first. On a CPU with bfloat16 dot products (AVX512-BF16, AMX-BF16) that
costs 1.6-2x: on an AMD Zen 5 (family 26, AVX512-BF16) a 4096^3 product ran at 376 GFLOP/s
in bfloat16 under "INDIVIDUAL_DOT,REDUCE", 232 in float32 and 64 in bfloat16 under
"DOT,REDUCE" (one process, 2026-12-24; 650 against 326 under XLA's default options in a
faster hour of that VM). So a bfloat16 model's programs on such a CPU keep their products
as individual dots (BF16_AUTO); float32 programs, and other CPUs, compile as above.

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
# The same for a bfloat16 model on a CPU with bfloat16 dot products: its products as
# individual dots (the only form that keeps them in bfloat16), the convolutions off YNNPACK.
INDIVIDUAL_DOTS = "LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT"
BF16_AUTO = {"inference": INDIVIDUAL_DOTS,
             "train": f"{INDIVIDUAL_DOTS},LIBRARY_FUSION_TYPE_REDUCE"}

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


def auto_value(program: str, dtype: str = "float32", bf16_dot: bool | None = None) -> str:
    """`--xla-ynnpack auto`'s value for `program` of a model computing in `dtype`: BF16_AUTO
    for bfloat16 on a CPU with bfloat16 dot products (bf16_dot: `cpu_identity()`'s when not
    given), AUTO otherwise."""
    if dtype == "bfloat16":
        if bf16_dot is None:
            from distinajax.hardware import cpu_identity
            bf16_dot = cpu_identity()["bf16_dot"]
        if bf16_dot:
            return BF16_AUTO[program]
    return AUTO[program]


def model_dtype(model: Any) -> str:
    """The compute dtype a model's programs are compiled for: `model.config.dtype` of the
    project's models, else a `dtype` field (a Flax module's), else "float32"."""
    dtype = getattr(getattr(model, "config", None), "dtype", None)
    if dtype is None:
        dtype = getattr(model, "dtype", None)
    if dtype is None:
        return "float32"
    import numpy as np
    return np.dtype(dtype).name if not isinstance(dtype, str) else dtype


def ynnpack_options(choice: str, program: str, backend: str | None = None,
                    dtype: str = "float32") -> dict[str, Any] | None:
    """Compiler options that keep `program` ("train" | "inference") of a model computing in
    `dtype` off YNNPACK where `choice` (YNNPACK_CHOICES) says so: "off" none of it, "auto"
    `auto_value(program, dtype)`. None where XLA's default stands (choice "on", a backend
    other than CPU, or a jaxlib without the option under "auto"). backend:
    jax.default_backend() when not given."""
    if choice not in YNNPACK_CHOICES:
        raise ValueError(f"xla_ynnpack={choice!r}; valid: {list(YNNPACK_CHOICES)}")
    if program not in PROGRAMS:
        raise ValueError(f"program={program!r}; valid: {list(PROGRAMS)}")
    if backend is None:
        import jax

        backend = jax.default_backend()
    if backend != "cpu" or choice == "on":
        return None
    value = NONE if choice == "off" else auto_value(program, dtype)
    if not ynn_option_supported(value):
        if choice == "off":
            import jax

            raise ValueError(
                f"--xla-ynnpack 'off', but this jaxlib ({jax.__version__}) has no CPU "
                f"compiler option {YNN_OPTION}: pass --xla-ynnpack 'auto' or 'on'")
        return None
    return {YNN_OPTION: value}


def compiler_options(scheduler: str = "auto", ynnpack: str = "auto", program: str = "train",
                     backend: str | None = None, dtype: str = "float32"
                     ) -> dict[str, Any] | None:
    """Every XLA compiler option of one program (for `jax.jit(compiler_options=...)`) of a
    model computing in `dtype` ("float32" | "bfloat16", `model.dtype`): the scheduler
    `--xla-scheduler` names and the library choice of `--xla-ynnpack`
    (`distinajax.runtime.RuntimeOptions.compiler_options` passes a process's choices).
    None when there is nothing to set."""
    out = {**(xla_scheduler_options(scheduler, backend) or {}),
           **(ynnpack_options(ynnpack, program, backend, dtype) or {})}
    return out or None
