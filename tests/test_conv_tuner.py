"""conv_impl=auto's tuner (distinajax/models/conv_tuner.py): the fastest form per pass,
cached per machine, recorded in the run folder and reused; the same numbers as lax."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from distinajax.models import conv_impl, conv_tuner
from distinajax.models.conv_impl import Geometry, Plan

G = Geometry(1, (16, 24), (3, 3), 8, 16, (1, 1), "float32")
G2 = Geometry(2, (16, 24), (3, 3), 8, 16, (2, 2), "float32")
# fake timings: "taps" fastest forward, "im2col" fastest input gradient, "gcol" / "s2d" the
# fastest weight gradient, "wino" (3x3 stride 1 only) second everywhere
FAKE_MS = {"fwd": {"xla": 3.0, "im2col": 2.0, "taps": 1.0, "wino": 1.5},
           "dx": {"xla": 3.0, "im2col": 1.0, "taps": 2.0, "wino": 1.5},
           "dw": {"xla": 5.0, "im2col": 4.0, "taps": 3.0, "ctaps": 2.0, "gcol": 1.0,
                  "s2d": 1.0, "wino": 1.5}}


class FakeTimer:
    def __init__(self):
        self.calls: list[tuple[str, str, str]] = []

    def __call__(self, pass_: str, form: str, g: Geometry) -> float:
        self.calls.append((pass_, form, conv_tuner.geometry_key(g)))
        return FAKE_MS[pass_][form] / 1e3


@pytest.fixture(autouse=True)
def tuning_on(monkeypatch):
    monkeypatch.setenv(conv_tuner.TUNING_ENV, "on")


def test_each_pass_gets_its_fastest_form_and_the_next_process_reads_the_cache(tmp_path):
    timer = FakeTimer()
    tuner = conv_tuner.Tuner(cache_dir=tmp_path, timer=timer)
    assert tuner.plan(G) == Plan("taps", "im2col", "gcol")
    assert tuner.plan(G2) == Plan("taps", "im2col", "s2d")  # gcol is for stride 1 only
    assert {(p, f) for p, f, _ in timer.calls} >= {("dw", "gcol"), ("dw", "s2d"),
                                                    ("dw", "ctaps")}
    assert not any(f == "s2d" for p, f, k in timer.calls if k == conv_tuner.geometry_key(G))
    # Winograd is timed in every pass of the 3x3 stride-1 geometry, never at stride 2
    assert {p for p, f, k in timer.calls if f == "wino"} == {"fwd", "dx", "dw"}
    assert not any(f == "wino" for p, f, k in timer.calls if k == conv_tuner.geometry_key(G2))
    n = len(timer.calls)
    assert tuner.plan(G) == Plan("taps", "im2col", "gcol") and len(timer.calls) == n
    saved = json.loads(tuner.cache_path.read_text())
    assert saved["jax"] == jax.__version__ and set(saved["plans"]) == {
        conv_tuner.geometry_key(G), conv_tuner.geometry_key(G2)}
    again = conv_tuner.Tuner(cache_dir=tmp_path, timer=FakeTimer())
    assert again.plan(G) == Plan("taps", "im2col", "gcol")
    assert again.timer.calls == [] and again.chosen[conv_tuner.geometry_key(G)]["source"] == "cache"
    assert "1 cache" in again.summary()


def test_a_forced_cache_entry_is_used(tmp_path):
    tuner = conv_tuner.Tuner(cache_dir=tmp_path, timer=FakeTimer())
    tuner.cache_path.parent.mkdir(parents=True, exist_ok=True)
    tuner.cache_path.write_text(json.dumps({"plans": {
        conv_tuner.geometry_key(G): {"plan": ["xla", "taps", "im2col"]}}}))
    assert tuner.plan(G) == Plan("xla", "taps", "im2col") and tuner.timer.calls == []


def test_a_changed_cpu_tunes_again(tmp_path, monkeypatch):
    first = conv_tuner.Tuner(cache_dir=tmp_path, timer=FakeTimer())
    first.plan(G)
    first_path = first.cache_path
    other = dict(conv_tuner.cpu_identity(), model="Another CPU", flags=["avx512f"])
    monkeypatch.setattr(conv_tuner, "cpu_identity", lambda: other)
    second = conv_tuner.Tuner(cache_dir=tmp_path, timer=FakeTimer())
    assert second.cache_path != first_path and first_path.exists()
    second.plan(G)
    assert second.timer.calls and second.chosen[conv_tuner.geometry_key(G)]["source"] == "tuned"


def test_off_and_an_exhausted_budget_give_the_rule_and_cache_nothing(tmp_path, monkeypatch):
    tuner = conv_tuner.Tuner(cache_dir=tmp_path, timer=FakeTimer(), budget_s=0.0)
    assert tuner.plan(G) == conv_impl.measured_plan(G)
    assert tuner.chosen[conv_tuner.geometry_key(G)]["source"] == "rule (tuning budget spent)"
    monkeypatch.setenv(conv_tuner.TUNING_ENV, "off")
    off = conv_tuner.Tuner(cache_dir=tmp_path, timer=FakeTimer())
    assert off.plan(G2) == conv_impl.measured_plan(G2) and off.timer.calls == []
    assert not tuner.cache_path.exists()
    monkeypatch.setenv(conv_tuner.TUNING_ENV, "on")
    monkeypatch.setattr(conv_tuner.jax, "process_count", lambda: 2)
    several = conv_tuner.Tuner(cache_dir=tmp_path, timer=FakeTimer())
    assert several.plan(G) == conv_impl.measured_plan(G) and several.timer.calls == []


def test_the_run_folders_record_wins_over_the_cache_and_timing(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    tuned = conv_tuner.Tuner(cache_dir=tmp_path / "cache", timer=FakeTimer())
    tuned.plan(G)
    assert tuned.record(run) == run / conv_tuner.RECORD_FILE
    # another machine's cache says otherwise; the run's record decides
    cache = tmp_path / "cache2"
    other = conv_tuner.Tuner(cache_dir=cache, timer=FakeTimer())
    other.cache_path.parent.mkdir(parents=True)
    other.cache_path.write_text(json.dumps({"plans": {
        conv_tuner.geometry_key(G): {"plan": ["xla", "xla", "xla"]}}}))
    assert other.load_recorded(run) == 1
    assert other.plan(G) == Plan("taps", "im2col", "gcol") and other.timer.calls == []
    assert conv_tuner.Tuner().load_recorded(tmp_path / "no_run") == 0


def test_each_run_in_a_process_gets_its_own_budget_and_its_own_record(tmp_path):
    """A sweep trains its rows in one process: each row times within its own budget, and a
    run's record wins over whatever the process chose for that shape before."""
    run_b = tmp_path / "b"
    run_b.mkdir()
    (run_b / conv_tuner.RECORD_FILE).write_text(json.dumps({"plans": {
        conv_tuner.geometry_key(G): {"plan": ["xla", "taps", "im2col"]}}}))
    tuner = conv_tuner.Tuner(cache_dir=tmp_path / "cache", budget_s=0.0, timer=FakeTimer())
    assert tuner.start_run() == 0
    assert tuner.plan(G) == conv_impl.measured_plan(G)  # budget 0: the rule, for row a
    assert tuner.load_recorded(run_b) == 1  # evaluating run b in the same process
    assert tuner.plan(G) == Plan("xla", "taps", "im2col")
    assert tuner.chosen[conv_tuner.geometry_key(G)]["source"] == "recorded"
    tuner.spent_s, tuner.budget_s = 1.0, 60.0
    assert tuner.start_run() == 0 and tuner.spent_s == 0.0 and not tuner.recorded
    assert tuner.plan(G) == Plan("taps", "im2col", "gcol")  # row c: timed
    assert tuner.start_run(run_b) == 1  # run b resumed
    assert tuner.plan(G) == Plan("xla", "taps", "im2col")


def test_weights_from_another_run_do_not_bring_its_convolution_forms(tiny_config, tmp_path,
                                                                     monkeypatch):
    """load_converted (a run's weights for a new run) reads no record: the new run keeps
    this machine's forms."""
    from distinajax import config as config_lib
    from distinajax.runs.folder import load_converted
    from distinajax.training.loop import train_and_evaluate

    monkeypatch.setenv(conv_tuner.TUNING_ENV, "off")
    monkeypatch.setattr(conv_tuner, "TUNER", conv_tuner.Tuner(cache_dir=tmp_path / "c"))
    cfg = config_lib.replace(tiny_config, model={"conv_impl": "auto"},
                             train={"max_steps": 2, "checkpoint_every_steps": 1,
                                    "progress": False})
    train_and_evaluate(cfg, tmp_path / "run", log=lambda s: None, stop_after_steps=1)
    assert (tmp_path / "run" / conv_tuner.RECORD_FILE).exists()
    fresh = conv_tuner.Tuner(cache_dir=tmp_path / "c")
    monkeypatch.setattr(conv_tuner, "TUNER", fresh)
    assert load_converted(tmp_path / "run", "latest")["params"]
    assert fresh.recorded == {}


def test_real_timings_and_the_tuned_convolution_equals_lax(tmp_path):
    """The timer on a real small geometry, then the tuned callable (whatever it chose)
    against lax's convolution: value and both gradients to float32 round-off."""
    forms = conv_tuner.candidates(G2)
    assert forms["dw"] == ("xla", "im2col", "taps", "ctaps", "s2d")
    assert conv_tuner.time_pass("dw", "s2d", G2) > 0
    tuner = conv_tuner.Tuner(cache_dir=tmp_path, budget_s=60.0)
    rng = np.random.default_rng(16)
    x = jnp.asarray(rng.standard_normal((2, 16, 24, 8)), jnp.float32)
    w = jnp.asarray(rng.standard_normal((3, 3, 8, 16)) * 0.1, jnp.float32)

    def tuned(x, w):
        return conv_impl.conv_general_dilated_planned(
            x, w, (2, 2), ((1, 1), (1, 1)), dimension_numbers=conv_impl.DIMS,
            planner=tuner.plan).sum() ** 2

    def ref(x, w):
        return lax.conv_general_dilated(x, w, (2, 2), ((1, 1), (1, 1)),
                                        dimension_numbers=conv_impl.DIMS).sum() ** 2

    got = jax.jit(jax.value_and_grad(tuned, (0, 1)))(x, w)
    want = jax.jit(jax.value_and_grad(ref, (0, 1)))(x, w)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_allclose(a, b, rtol=2e-5, atol=1e-3 * float(np.abs(b).max()))
    [entry] = tuner.chosen.values()
    assert entry["source"] == "tuned" and set(entry["ms"]) == {"fwd", "dx", "dw"}


def test_a_run_records_its_forms_and_resume_and_evaluate_reuse_them(tiny_config, tmp_path,
                                                                    monkeypatch):
    from distinajax import config as config_lib
    from distinajax.runs.folder import restore_run
    from distinajax.training.loop import setup_run, train_and_evaluate

    monkeypatch.setenv(conv_tuner.TUNING_ENV, "off")  # the rule's forms, recorded all the same
    monkeypatch.setattr(conv_tuner, "TUNER", conv_tuner.Tuner(cache_dir=tmp_path / "c"))
    cfg = config_lib.replace(tiny_config, model={"conv_impl": "auto"},
                             train={"max_steps": 2, "checkpoint_every_steps": 1,
                                    "progress": False})
    lines: list[str] = []
    # one step and its checkpoint (no validation to compile): enough for a record
    train_and_evaluate(cfg, tmp_path / "run", log=lines.append, stop_after_steps=1)
    record = json.loads((tmp_path / "run" / conv_tuner.RECORD_FILE).read_text())
    assert record["plans"] and any("conv_impl=auto:" in line for line in lines)
    recorded = {k: v.get("plan", v.get("level_dw")) for k, v in record["plans"].items()}
    assert any(k.startswith("levels_") for k in recorded)  # the heads' weight gradients
    for how in ("evaluate", "resume"):
        fresh = conv_tuner.Tuner(cache_dir=tmp_path / "c")
        monkeypatch.setattr(conv_tuner, "TUNER", fresh)
        if how == "evaluate":
            restore_run(tmp_path / "run", "latest")
        else:
            setup_run(None, tmp_path / "run", resume=True, overwrite=False,
                      distance_loss=None, log=lambda s: None).close()
        assert {k: v if isinstance(v, str) else list(v)
                for k, v in fresh.recorded.items()} == recorded, how
    # predict: compiled when built, with the record, so a training run started later in
    # the process (which starts the tuner afresh) cannot change its forms
    from distinajax.inference.predictor import Predictor

    fresh = conv_tuner.Tuner(cache_dir=tmp_path / "c")
    monkeypatch.setattr(conv_tuner, "TUNER", fresh)
    predictor = Predictor(tmp_path / "run", "latest", batch_size=1)
    assert fresh.chosen and all(v["source"] == "recorded" for v in fresh.chosen.values())
    fresh.start_run()
    predictor.predict_batch([np.zeros((40, 120, 3), np.uint8)])
    assert fresh.chosen == {}  # nothing traced at predict time


def test_forms_are_timed_with_their_dtypes_compiler_options_and_cached_under_them(
        monkeypatch):
    """A bfloat16 geometry is timed as a bfloat16 train step compiles (its products as
    individual dots where the CPU has bfloat16 dot products), and the cache key holds those
    options, the forms there are and their code's revision: a change of any times again."""
    before = conv_tuner.machine_key()
    seen = []
    real, real_dw = conv_tuner.compiler_options, conv_tuner.DW_FORMS

    def spy(**kw):
        seen.append(kw.get("dtype"))
        return real(**kw)

    monkeypatch.setattr(conv_tuner, "compiler_options", spy)
    tiny = Geometry(1, (4, 4), (3, 3), 2, 2, (1, 1), "bfloat16")
    assert conv_tuner.time_pass("dw", "ctaps", tiny, reps=1) > 0
    assert seen == ["bfloat16"]
    monkeypatch.setattr(conv_tuner, "compiler_options",
                        lambda **kw: {"xla_cpu_experimental_ynn_fusion_type": kw["dtype"]})
    assert conv_tuner.machine_key() != before
    monkeypatch.setattr(conv_tuner, "compiler_options", real)
    monkeypatch.setattr(conv_tuner, "DW_FORMS", (*conv_tuner.DW_FORMS, "new"))
    assert conv_tuner.machine_key() != before
    monkeypatch.setattr(conv_tuner, "DW_FORMS", real_dw)
    assert conv_tuner.machine_key() == before
    monkeypatch.setattr(conv_tuner, "FORMS_REVISION", conv_tuner.FORMS_REVISION + 1)
    assert conv_tuner.machine_key() != before  # a form's code changed: time again


def test_cache_key_follows_the_huge_page_tunable(monkeypatch):
    """Timings taken with malloc on 4 KiB pages (a fault per page of every fresh buffer) do
    not stand for a process on huge pages, and the other way round: the key holds the
    glibc.malloc.hugetlb value, read among any other tunables."""
    from distinajax import memory

    monkeypatch.delenv("GLIBC_TUNABLES", raising=False)
    plain = conv_tuner.machine_key()
    assert memory.malloc_hugetlb() == "0"
    monkeypatch.setenv("GLIBC_TUNABLES", "glibc.malloc.arena_max=2:glibc.malloc.hugetlb=1")
    assert memory.malloc_hugetlb() == "1"
    huge = conv_tuner.machine_key()
    assert huge != plain
    monkeypatch.setenv("GLIBC_TUNABLES", "glibc.malloc.arena_max=2")
    assert conv_tuner.machine_key() == plain
