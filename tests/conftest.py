"""Shared test helpers."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

# One persistent XLA compilation cache for the whole suite (its subprocesses and pytest-xdist
# workers too): the tiny model is compiled by many tests, and every compile after the first
# becomes a cache read. It lives in the user's cache folder, not the checkout, so a fresh
# clone on the same machine reuses it (entries are keyed by the program, jax version and
# flags: a changed model compiles anew). JAX_COMPILATION_CACHE_DIR overrides it.
_CACHE_HOME = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(_CACHE_HOME / "distinajax" / "jax-tests"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
# Tests check behaviour, not speed: XLA's backend optimisations double compile time, and the
# tiny models here run for a few steps only. Without them, the CPU compiler's older
# elemental emitters compile the tiny train step in about half the time of its fusion
# emitters (3.7 against 6.8 s on a 2-core AMD EPYC) to the same loss bit for bit and the same
# step time; with the optimisations on, the fusion emitters are the faster to compile.


def _xla_knows(flag: str) -> bool:
    """Whether this jaxlib's XLA accepts `flag` (an unknown flag in XLA_FLAGS aborts every
    process): asked once, in a subprocess, and remembered for the xdist workers."""
    key = "DISTINAJAX_TESTS_XLA_" + flag.lstrip("-").split("=")[0].upper()
    if key not in os.environ:
        probe = subprocess.run([sys.executable, "-c", "import jax; jax.jit(lambda x: x + 1)(1)"],
                               env=dict(os.environ, XLA_FLAGS=flag, JAX_PLATFORMS="cpu"),
                               capture_output=True, timeout=300)
        os.environ[key] = "1" if probe.returncode == 0 else "0"
    return os.environ[key] == "1"


_FUSION = "--xla_cpu_use_fusion_emitters=false"
for _flag in ("--xla_backend_optimization_level=0", _FUSION):
    if _flag.split("=")[0] not in os.environ.get("XLA_FLAGS", "") and \
            (_flag != _FUSION or _xla_knows(_flag)):
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _flag).strip()

# What a test that runs many steps compiles its step with instead (`.compile(compiler_options=
# OPTIMISED)`): the CPU compiler's full optimisation, with the fusion emitters its learned
# bounds were measured with.
# FUSION_EMITTERS: compiler options that turn them back on (empty where the flag is unknown).
FUSION_EMITTERS = ({"xla_cpu_use_fusion_emitters": True}
                   if _FUSION.split("=")[0] in os.environ.get("XLA_FLAGS", "") else {})
OPTIMISED = {"xla_backend_optimization_level": 3, **FUSION_EMITTERS}

# conv_impl=auto times the convolution forms of every new shape on this CPU (a cache per
# machine): the suite keeps the fitted rule, and tests/test_conv_tuner.py tests the tuner.
os.environ.setdefault("DISTINAJAX_CONV_TUNING", "off")

# The tiny preset's model at ResNet-18's full width (configs/tiny.py narrows it), for tests
# that need a 2-step run to detect something already.
FULL_WIDTH = {"backbone_width": 64, "group_norm_groups": 32}

# Real KITTI files live beside the project, never inside it: ../shared/data.
SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def shared_data_path(*parts: str) -> Path:
    """SHARED_DATA/parts..., or skip the calling test with a clear message when it is absent."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"real data not found at {path} (expected ../shared/data beside the project)")
    return path


@pytest.fixture
def shared_data() -> Path:
    """The shared real-data folder (see its README.md); skips the test when absent."""
    return shared_data_path()


@pytest.fixture(scope="session")
def tiny_synthetic_root(tmp_path_factory) -> Path:
    """24 generated KITTI-format frames (with split files), made once per test session."""
    from distinajax.data import synthetic

    root = tmp_path_factory.mktemp("synthetic_tiny")
    synthetic.generate(root, frames=24, seed=16)
    return root


@pytest.fixture(scope="session")
def tiny_config(tiny_synthetic_root):
    """configs/tiny.py pointed at the session's generated frames."""
    from distinajax import config as config_lib

    cfg = config_lib.load_preset("tiny")
    return config_lib.replace(cfg, data={"root": str(tiny_synthetic_root)})


@pytest.fixture(scope="session")
def tiny_models():
    """The small model (model_helpers.SIGMA_TINY) with model.distance_uncertainty none and
    laplace: {choice: (variables, outputs)}, initialised and run once (test_heads, test_export)."""
    from model_helpers import SIGMA_TINY as TINY
    from model_helpers import init_and_apply as _init

    from distinajax.config import ModelConfig

    return {u: _init(ModelConfig(**TINY, distance_uncertainty=u)) for u in ("none", "laplace")}
