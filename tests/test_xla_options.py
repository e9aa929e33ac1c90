"""--xla-ynnpack: which programs the CPU backend compiles with YNNPACK's kernels, and that
the choice reaches the compiled train step, evaluation step and predict forward."""

from __future__ import annotations

import pytest

from distinajax import xla_options
from distinajax.xla_options import YNN_OPTION, compiler_options, ynnpack_options

OFF = {YNN_OPTION: ""}
CONVS_OFF = {YNN_OPTION: "LIBRARY_FUSION_TYPE_DOT,LIBRARY_FUSION_TYPE_REDUCE"}
MEMORY = {"xla_cpu_scheduler_type": "CPU_SCHEDULER_TYPE_MEMORY_OPTIMIZED"}


@pytest.fixture
def supported(monkeypatch):
    monkeypatch.setattr(xla_options, "ynn_option_supported", lambda value="": True)


def test_choices_per_program_and_backend(supported):
    assert ynnpack_options("auto", "inference", "cpu") == OFF
    # a train step: convolutions on XLA's own kernels, products and reductions on YNNPACK
    assert ynnpack_options("auto", "train", "cpu") == CONVS_OFF
    assert ynnpack_options("off", "train", "cpu") == OFF
    assert ynnpack_options("off", "inference", "cpu") == OFF
    for program in ("train", "inference"):
        assert ynnpack_options("on", program, "cpu") is None
        for choice in ("auto", "on", "off"):  # a CPU compiler option only
            assert ynnpack_options(choice, program, "gpu") is None
    with pytest.raises(ValueError, match="xla_ynnpack='fast'"):
        ynnpack_options("fast", "train", "cpu")
    with pytest.raises(ValueError, match="program='eval'"):
        ynnpack_options("auto", "eval", "cpu")


def test_compiler_options_merge_scheduler_and_library(supported):
    assert compiler_options("auto", "auto", "inference", "cpu") == {**MEMORY, **OFF}
    assert compiler_options("auto", "auto", "train", "cpu") == {**MEMORY, **CONVS_OFF}
    assert compiler_options("default", "off", "train", "cpu") == OFF
    assert compiler_options("default", "on", "inference", "cpu") is None
    assert compiler_options("auto", "off", "inference", "gpu") is None


def test_a_jaxlib_without_the_option(monkeypatch):
    """auto falls back to XLA's default; an explicit off says what to set instead."""
    monkeypatch.setattr(xla_options, "ynn_option_supported", lambda value="": False)
    assert ynnpack_options("auto", "inference", "cpu") is None
    assert compiler_options("auto", "auto", "inference", "cpu") == MEMORY
    with pytest.raises(ValueError, match=r"--xla-ynnpack 'off'.*--xla-ynnpack 'auto' or 'on'"):
        ynnpack_options("off", "inference", "cpu")


def test_runtime_choices():
    from distinajax.runtime import XLA_YNNPACK, RuntimeOptionError, RuntimeOptions

    assert XLA_YNNPACK == xla_options.YNNPACK_CHOICES
    assert RuntimeOptions().xla_ynnpack == "auto"
    with pytest.raises(RuntimeOptionError, match=r"--xla-ynnpack 'yes' is not valid"):
        RuntimeOptions(xla_ynnpack="yes")


def test_the_default_runtime_compiles_what_auto_always_did(supported):
    """No flag and no environment variable: the options of "auto", "auto" for every program
    and backend, as every compile had before the choices left the config."""
    from distinajax.runtime import RuntimeOptions

    default = RuntimeOptions.from_env({})
    assert default == RuntimeOptions()
    for program in xla_options.PROGRAMS:
        for backend in ("cpu", "gpu"):
            assert default.compiler_options(program, backend) == compiler_options(
                "auto", "auto", program, backend)
    assert default.compiler_options("train", "cpu") == {**MEMORY, **CONVS_OFF}


def test_this_jaxlib_accepts_the_option():
    """The pinned jax range's CPU compiler knows the option (else "auto" silently stays on
    YNNPACK and inference loses the measured 11-17 %)."""
    import jax

    if jax.default_backend() != "cpu":
        pytest.skip("a CPU compiler option")
    xla_options.ynn_option_supported.cache_clear()
    assert xla_options.ynn_option_supported()
    assert xla_options.ynn_option_supported(xla_options.CONVOLUTIONS_OFF)


def _ynn_fusions(compiled) -> int:
    return compiled.as_text().count('"__ynn_fusion"')


def test_the_choice_reaches_every_compiled_program(tiny_config):
    """With "auto", predict's forward and the evaluation step compile with no YNNPACK fusion
    and the train step with fewer of them than under "on" (its convolutions left); "on"
    keeps predict's forward on YNNPACK. Outputs agree to
    float32 round-off."""
    import jax
    import numpy as np

    from distinajax import config as config_lib
    from distinajax.anchors import AnchorGenerator
    from distinajax.evaluation.runner import make_evaluation_steps
    from distinajax.inference.program import make_predict_fn
    from distinajax.losses import make_detection_loss
    from distinajax.matching import Matcher
    from distinajax.optim import make_optimizer
    from distinajax.runs.state import create_train_state
    from distinajax.training.train_step import make_train_step

    if jax.default_backend() != "cpu" or not xla_options.ynn_option_supported():
        pytest.skip("a CPU compiler option this jaxlib lacks")
    cfg = tiny_config
    tx, schedule = make_optimizer(cfg.optim, 10)
    model, state = create_train_state(cfg, tx, jax.random.key(16))
    images = np.random.default_rng(0).normal(size=(1, *cfg.data.canvas, 3)).astype(np.float32)

    outs = {}
    for choice in ("auto", "on"):
        compiled = make_predict_fn(model, "auto", choice).lower(
            state.variables(), images).compile()
        outs[choice] = jax.device_get(compiled(state.variables(), images))
        if choice == "auto":
            assert _ynn_fusions(compiled) == 0
        else:
            assert _ynn_fusions(compiled) > 0  # XLA's default: convolutions on YNNPACK
    for name in outs["on"]:
        a, b = outs["auto"][name], outs["on"][name]
        np.testing.assert_allclose(a, b, atol=1e-5 * max(1.0, float(np.abs(b).max())))

    anchors = AnchorGenerator.from_config(cfg.anchors, cfg.model.levels)(cfg.data.canvas)
    step = make_train_step(model, tx, schedule, make_detection_loss(cfg.loss), anchors.boxes,
                           Matcher.from_config(cfg.anchors), donate=False)
    h, w = cfg.data.canvas
    batch = {
        "image": images, "boxes": np.array([[[10, 10, 60, 50]]], np.float32),
        "box_valid": np.ones((1, 1), bool), "labels": np.ones((1, 1), np.int32),
        "distances": np.full((1, 1), 20.0, np.float32),
        "ignore_boxes": np.zeros((1, 1, 4), np.float32),
        "ignore_valid": np.zeros((1, 1), bool), "valid": np.ones((1,), bool),
    }
    fusions = {}
    for choice in ("auto", "on"):
        step = make_train_step(model, tx, schedule, make_detection_loss(cfg.loss),
                               anchors.boxes, Matcher.from_config(cfg.anchors), donate=False,
                               xla_ynnpack=choice)
        fusions[choice] = _ynn_fusions(step.lower(state, batch).compile())
    # auto: the train step's convolutions leave YNNPACK (its products stay)
    assert fusions["on"] > fusions["auto"]
    eval_step, _ = make_evaluation_steps(config_lib.replace(cfg, eval={"nms": "host"}), model)
    assert _ynn_fusions(eval_step.lower(state.variables(), batch).compile()) == 0
    # evaluate.py's --xla-ynnpack on reaches the evaluation step (its RuntimeOptions)
    from distinajax.runtime import RuntimeOptions

    eval_on, _ = make_evaluation_steps(config_lib.replace(cfg, eval={"nms": "host"}), model,
                                       runtime=RuntimeOptions(xla_ynnpack="on"))
    assert _ynn_fusions(eval_on.lower(state.variables(), batch).compile()) > 0
