"""What CPU this is: the model name, family and the vector and matrix units it has.

Speed figures name the CPU they were measured on (benchmarks record `cpu_identity()`), and
whether the CPU has bfloat16 dot products (AVX512-BF16 or AMX-BF16) decides whether
bfloat16 can pay at all: without them XLA emulates bfloat16 arithmetic in float32.
"""

from __future__ import annotations

import functools
import platform

# The flags that decide which convolution and matmul kernels can run fast.
VECTOR_FLAGS = ("avx2", "fma", "avx512f", "avx512_vnni", "avx512_bf16", "avx512_fp16",
                "amx_tile", "amx_bf16", "amx_int8")
BF16_FLAGS = ("avx512_bf16", "amx_bf16")


@functools.cache
def cpu_identity(cpuinfo: str = "/proc/cpuinfo") -> dict:
    """{'model', 'vendor', 'family', 'model_id', 'flags': [VECTOR_FLAGS present],
    'bf16_dot': bool} of the first CPU listed in `cpuinfo` (Linux); the model from
    `platform.processor()` and no flags elsewhere."""
    fields: dict[str, str] = {}
    try:
        with open(cpuinfo) as f:
            for line in f:
                if not line.strip():
                    break  # the first processor's block is enough
                key, _, value = line.partition(":")
                fields[key.strip()] = value.strip()
    except OSError:
        pass
    flags = set(fields.get("flags", "").split())
    present = [f for f in VECTOR_FLAGS if f in flags]
    return {
        "model": fields.get("model name") or platform.processor() or "unknown CPU",
        "vendor": fields.get("vendor_id", ""),
        "family": fields.get("cpu family", ""),
        "model_id": fields.get("model", ""),
        "flags": present,
        "bf16_dot": any(f in flags for f in BF16_FLAGS),
    }


def describe_cpu(identity: dict | None = None) -> str:
    """One line: 'AMD EPYC (family 23 model 49; avx2 fma)'."""
    c = identity or cpu_identity()
    fam = f"family {c['family']} model {c['model_id']}; " if c["family"] else ""
    return f"{c['model']} ({fam}{' '.join(c['flags']) or 'no AVX2'})"


def bfloat16_note(dtype: str, backend: str) -> str | None:
    """The one line a bfloat16 run on a CPU without bfloat16 dot products logs (XLA then
    converts every product to float32 and back, so it runs slower than float32); None
    where bfloat16 can pay (or is not asked for)."""
    if dtype != "bfloat16" or backend != "cpu" or cpu_identity()["bf16_dot"]:
        return None
    return (f"note: model.dtype=bfloat16 on {describe_cpu()}, which has no bfloat16 dot "
            "products (avx512_bf16 / amx_bf16): the products are computed in float32 with "
            "conversions around them, slower than model.dtype=float32 on this CPU")
