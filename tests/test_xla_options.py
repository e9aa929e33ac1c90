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


IDOT_TRAIN = {YNN_OPTION: "LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT,LIBRARY_FUSION_TYPE_REDUCE"}
IDOT = {YNN_OPTION: "LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT"}


@pytest.mark.parametrize("bf16_dot", [True, False])
def test_a_bfloat16_model_keeps_its_products_in_bfloat16_where_the_cpu_has_them(
        supported, monkeypatch, bf16_dot):
    """auto: a bfloat16 model's programs on a CPU with bfloat16 dot products keep their
    products as YNNPACK's individual dots (else XLA converts them to float32); float32 models
    and CPUs without them compile as before; on and off are not changed by the dtype."""
    import distinajax.hardware as hardware

    real = hardware.cpu_identity()
    monkeypatch.setattr(hardware, "cpu_identity", lambda: {**real, "bf16_dot": bf16_dot})
    bf16 = {"train": IDOT_TRAIN, "inference": IDOT} if bf16_dot else \
        {"train": CONVS_OFF, "inference": OFF}
    for program in xla_options.PROGRAMS:
        assert compiler_options("auto", "auto", program, "cpu", dtype="bfloat16") == \
            {**MEMORY, **bf16[program]}
        assert compiler_options("auto", "auto", program, "cpu", dtype="float32") == \
            compiler_options("auto", "auto", program, "cpu")
        assert ynnpack_options("off", program, "cpu", dtype="bfloat16") == OFF
        assert ynnpack_options("on", program, "cpu", dtype="bfloat16") is None
        assert ynnpack_options("auto", program, "gpu", dtype="bfloat16") is None


def test_model_dtype_reads_the_config_or_the_module():
    import jax.numpy as jnp

    from distinajax import config as config_lib
    from distinajax.models.distinanet import DistinaNet

    cfg = config_lib.load_preset("tiny")
    assert xla_options.model_dtype(DistinaNet(cfg.model)) == "float32"
    bf = config_lib.replace(cfg, model={"dtype": "bfloat16"})
    assert xla_options.model_dtype(DistinaNet(bf.model)) == "bfloat16"

    class Module:
        dtype = jnp.bfloat16

    assert xla_options.model_dtype(Module()) == "bfloat16"
    assert xla_options.model_dtype(object()) == "float32"


def test_bfloat16_products_stay_bfloat16_as_individual_dots():
    """The compiled product itself: under the float32 train step's value XLA converts
    bfloat16 operands to float32 before the product; under the bfloat16 value it does not.
    Checked where it is measured: a CPU with bfloat16 dot products."""
    import jax
    import jax.numpy as jnp
    from jax import lax

    from distinajax.hardware import cpu_identity

    if jax.default_backend() != "cpu" or not xla_options.ynn_option_supported(
            xla_options.BF16_AUTO["train"]):
        pytest.skip("a CPU compiler option this jaxlib lacks")
    if not cpu_identity()["bf16_dot"]:
        pytest.skip("this CPU has no bfloat16 dot products (avx512_bf16 / amx_bf16): XLA "
                    "may convert bfloat16 products whatever the option")
    a = jnp.zeros((256, 256), jnp.bfloat16)
    fn = jax.jit(lambda x, y: lax.dot(x, y, preferred_element_type=jnp.float32))

    def converts(value: str) -> int:
        return fn.lower(a, a).compile(compiler_options={YNN_OPTION: value}).as_text().count(
            "convert(")

    assert converts(xla_options.CONVOLUTIONS_OFF) > 0
    assert converts(xla_options.BF16_AUTO["train"]) == 0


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


def test_train_eval_and_predict_programs_compile_for_the_models_dtype(monkeypatch, tiny_config):
    """make_train_step, make_eval_step and make_predict_fn ask for the options of the
    model's own dtype (a bfloat16 model: its products as individual dots where they pay)."""
    import numpy as np
    import optax

    from distinajax import config as config_lib
    from distinajax.evaluation import eval_step
    from distinajax.inference import program
    from distinajax.matching import Matcher
    from distinajax.models.distinanet import DistinaNet
    from distinajax.training import train_step

    seen = []

    def spy(*args, **kw):
        seen.append((args[2], kw.get("dtype")))
        return None

    for mod in (train_step, eval_step, program):
        monkeypatch.setattr(mod, "compiler_options", spy)
    cfg = config_lib.replace(tiny_config, model={"dtype": "bfloat16"})
    model = DistinaNet(cfg.model)
    matcher = Matcher.from_config(cfg.anchors)
    anchors = np.zeros((1, 4), np.float32)
    train_step.make_train_step(model, optax.sgd(0.1), optax.constant_schedule(0.1),
                               lambda *a: None, anchors, matcher)
    eval_step.make_eval_step(model, lambda *a: None, anchors, matcher)
    program.make_predict_fn(model)
    assert seen == [("train", "bfloat16"), ("inference", "bfloat16"),
                    ("inference", "bfloat16")]
