"""`model.conv_impl=auto`: each convolution pass in the form measured fastest on this CPU.

The fitted rule (`conv_impl.measured_plan`) was measured on one CPU; the fastest forms move
with the vector units (AVX2, AVX-512, AMX) and the jax version. So on CPU, `auto` asks a
`Tuner` for each convolution geometry it compiles (batch, input size, kernel, channels,
strides, dtype): the plan recorded in the run folder if there is one, else the on-disk
cache of this machine, else a short timing of every candidate form of each pass (forward,
input gradient, weight gradient: `PASS_FORMS` / `DW_FORMS`, each compiled on its own with
the train step's compiler options, best of `REPS` runs), within a time budget per run;
a geometry beyond the budget gets the rule (and is timed by a later run), and so does every
geometry of a run of several processes (they must compile one program). All forms give the
same numbers to float32 round-off (tests/test_conv_impl.py).

A head's 3x3 layer runs one kernel over every pyramid level (conv_impl.conv_levels_planned);
its weight gradient, a sum over the levels, is either each level's own form summed or one
Winograd weight gradient over all levels' tiles (`level_dw`, "each" / "wino"), timed as the
whole layer's gradients (its forward is the same either way) and cached and recorded beside
the plans under a `levels_...` key (tests/test_conv_levels.py).

    cache    ~/.cache/distinajax/conv_plans/<key>.json ($DISTINAJAX_CONV_CACHE), key: the
             CPU (model, family, vector flags) and the jax version: a changed CPU tunes again
    record   RUN/conv_plans.json (`record` / `load_recorded`): resume, evaluate, predict and
             export compile the forms the run trained with
    switches model.conv_impl=rule (or $DISTINAJAX_CONV_TUNING=off): the fitted rule, no
             timing; $DISTINAJAX_CONV_TUNING_SECONDS: the budget (default 120 s)

The tuner runs while a program is traced (the planner is called with static shapes), so its
timings are separate small programs run before the model's own compile.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from distinajax.files import atomic_write_text
from distinajax.hardware import cpu_identity
from distinajax.memory import malloc_hugetlb
from distinajax.models import conv_impl, winograd
from distinajax.models.conv_impl import DW_FORMS, PASS_FORMS, Geometry, Plan
from distinajax.xla_options import compiler_options

TUNING_ENV = "DISTINAJAX_CONV_TUNING"
BUDGET_ENV = "DISTINAJAX_CONV_TUNING_SECONDS"
CACHE_ENV = "DISTINAJAX_CONV_CACHE"
DEFAULT_BUDGET_S = 120.0
REPS = 3  # timed runs per candidate after one warm-up; the best counts
# A candidate whose patch matrix would exceed this many elements is not timed (memory).
MAX_PATCH_ELEMENTS = 1 << 26
RECORD_FILE = "conv_plans.json"


def geometry_key(g: Geometry) -> str:
    """'b1_80x256_k3x3_256-256_s1x1_float32': one geometry, as cache and record name it."""
    return (f"b{g.batch}_{g.in_hw[0]}x{g.in_hw[1]}_k{g.kernel_hw[0]}x{g.kernel_hw[1]}_"
            f"{g.cin}-{g.cout}_s{g.strides[0]}x{g.strides[1]}_{g.dtype}")


def levels_key(geos: tuple[Geometry, ...]) -> str:
    """'levels_b1_40x128+20x64_k3x3_256-256_s1x1_bfloat16': one kernel over several inputs
    (conv_impl.conv_levels_planned), as cache and record name its weight-gradient choice."""
    g = geos[0]
    sizes = "+".join(f"{x.in_hw[0]}x{x.in_hw[1]}" for x in geos)
    return (f"levels_b{g.batch}_{sizes}_k{g.kernel_hw[0]}x{g.kernel_hw[1]}_{g.cin}-{g.cout}_"
            f"s{g.strides[0]}x{g.strides[1]}_{g.dtype}")


# Raised whenever a form's code changes its speed, so that cached timings of the old code are
# not reused (every machine times again once).
FORMS_REVISION = 2


def machine_key() -> str:
    """What a cached timing depends on: the CPU, the jax version, the compiler options the
    forms are timed with, the forms there are (a new form times again), their code's
    revision (FORMS_REVISION) and whether malloc
    maps large buffers on huge pages (memory.malloc_hugetlb: without them a form with a
    large patch matrix pays a page fault per 4 KiB of it on every call, 47-65 ms against
    12-17 ms for P3's 3x3 one on the Zen 5) (16 hex digits)."""
    c = cpu_identity()
    timed_with = [compiler_options(dtype=d) for d in ("float32", "bfloat16")]
    text = json.dumps([c["model"], c["vendor"], c["family"], c["model_id"], c["flags"],
                       jax.__version__, timed_with, PASS_FORMS, DW_FORMS,
                       FORMS_REVISION, malloc_hugetlb()], sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def default_cache_dir() -> Path:
    home = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return Path(os.environ.get(CACHE_ENV) or home / "distinajax" / "conv_plans")


def tuning_enabled() -> bool:
    return os.environ.get(TUNING_ENV, "on").strip().lower() not in ("off", "0", "false", "no")


def candidates(g: Geometry) -> dict[str, tuple[str, ...]]:
    """The forms worth timing per pass: all that apply to this geometry, less the im2col
    forms whose patch matrix would not fit in memory."""
    k2 = g.kernel_hw[0] * g.kernel_hw[1]
    big = g.rows * k2 * max(g.cin, g.cout) > MAX_PATCH_ELEMENTS
    wino = winograd.applies(g.kernel_hw, g.strides)
    fx = tuple(f for f in PASS_FORMS
               if not (big and f == "im2col") and (wino or f != "wino"))
    dw = [f for f in DW_FORMS if not (big and f == "im2col") and (wino or f != "wino")]
    if g.strides == (1, 1):
        dw.remove("s2d")
    else:
        dw.remove("gcol")
    return {"fwd": fx, "dx": fx, "dw": tuple(dw)}


def _pass_fn(pass_: str, form: str, g: Geometry, pads) -> Callable:
    args = (g.strides, pads, (1, 1))
    if pass_ == "fwd":
        return lambda x, w, gy: conv_impl.forward_form(form, x, w, *args)
    if pass_ == "dx":
        return lambda x, w, gy: conv_impl.input_grad_form(form, x, w, gy, *args)
    return lambda x, w, gy: conv_impl.weight_grad_form(form, x, w, gy, *args)


def _inputs(g: Geometry, rng: np.random.Generator):
    dtype = jnp.dtype(g.dtype)
    x = jnp.asarray(rng.standard_normal((g.batch, *g.in_hw, g.cin), np.float32), dtype)
    gy = jnp.asarray(rng.standard_normal((g.batch, *g.out_hw, g.cout), np.float32), dtype)
    return x, gy


def _best_seconds(fn: Callable, args: tuple, dtype: str, reps: int) -> float:
    """Best of `reps` runs of jit(fn)(*args) after a warm-up, compiled with the compiler
    options of a train step in `dtype`. The planner is called while the model's program is
    traced: this program runs eagerly, outside that trace."""
    with jax.ensure_compile_time_eval():
        compiled = jax.jit(fn, compiler_options=compiler_options(dtype=dtype)).lower(
            *args).compile()
        jax.block_until_ready(compiled(*args))
        best = float("inf")
        for _ in range(reps):
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(*args))
            best = min(best, time.perf_counter() - t0)
    return best


def time_pass(pass_: str, form: str, g: Geometry, reps: int = REPS) -> float:
    """Seconds of one pass of geometry `g` in `form`: best of `reps` runs after a warm-up,
    compiled alone with the compiler options of a train step in `g.dtype`."""
    pads = conv_impl.normalize_padding("SAME", g.in_hw, g.kernel_hw, g.strides, (1, 1))
    rng = np.random.default_rng(16)
    with jax.ensure_compile_time_eval():
        x, gy = _inputs(g, rng)
        w = jnp.asarray(rng.standard_normal((*g.kernel_hw, g.cin, g.cout), np.float32),
                        jnp.dtype(g.dtype))
    return _best_seconds(_pass_fn(pass_, form, g, pads), (x, w, gy), g.dtype, reps)


def time_level_dw(form: str, geos: tuple[Geometry, ...], plans: tuple[Plan, ...],
                  reps: int = REPS) -> float:
    """Seconds of one kernel's layer over the inputs `geos`, both gradients (the loss is
    linear in the outputs, so XLA drops the forward, the same in either form), every input's
    passes as `plans` say and the weight gradient over all of them in `form`
    (conv_impl.LEVEL_DW_FORMS). The whole layer rather than the weight gradient alone, which
    misled: float32 over P3-P7 at 320x1024, 256 channels (Zen 5), "wino" alone took 0.79x
    "each" where the layer with it took 1.43x (a stacking copy of its concatenated planes,
    since left out, that XLA placed beside the layer's other passes)."""
    rng = np.random.default_rng(16)
    g0 = geos[0]
    with jax.ensure_compile_time_eval():
        xs, gys = zip(*[_inputs(g, rng) for g in geos], strict=True)
        w = jnp.asarray(rng.standard_normal((*g0.kernel_hw, g0.cin, g0.cout), np.float32),
                        jnp.dtype(g0.dtype))
    by_geometry = dict(zip(geos, plans, strict=True))

    def layer(w, xs, gys):
        def loss(w, xs):
            ys = conv_impl.conv_levels_planned(
                xs, w, g0.strides, "SAME", dimension_numbers=conv_impl.DIMS,
                planner=by_geometry.__getitem__, level_dw=lambda _: form)
            return sum(jnp.vdot(y.astype(jnp.float32), gy.astype(jnp.float32))
                       for y, gy in zip(ys, gys, strict=True))
        return jax.grad(loss, argnums=(0, 1))(w, xs)

    return _best_seconds(layer, (w, list(xs), list(gys)), g0.dtype, reps)


class Tuner:
    """Chooses `auto`'s plan per geometry: recorded, cached, timed, or the rule."""

    def __init__(self, cache_dir: Path | None = None, budget_s: float | None = None,
                 rule: Callable[[Geometry], Plan] = conv_impl.measured_plan,
                 timer: Callable[[str, str, Geometry], float] = time_pass,
                 level_timer: Callable[..., float] = time_level_dw):
        self.cache_dir = cache_dir
        self.budget_s = budget_s
        self.rule, self.timer, self.level_timer = rule, timer, level_timer
        # geometry_key -> Plan, levels_key -> a LEVEL_DW_FORMS name
        self.recorded: dict[str, Plan | str] = {}
        # key -> {"plan" (or "level_dw"), "source", ("ms")}
        self.chosen: dict[str, dict[str, Any]] = {}
        self.spent_s = 0.0
        self._cache: dict[str, dict] | None = None

    # where the settings come from when not given (the environment, read when first used)
    @property
    def cache_path(self) -> Path:
        return (self.cache_dir or default_cache_dir()) / f"{machine_key()}.json"

    @property
    def budget(self) -> float:
        if self.budget_s is not None:
            return self.budget_s
        try:
            return float(os.environ.get(BUDGET_ENV, DEFAULT_BUDGET_S))
        except ValueError:
            return DEFAULT_BUDGET_S

    def plan(self, g: Geometry) -> Plan:
        key = geometry_key(g)
        if key in self.chosen:
            return Plan(*self.chosen[key]["plan"])
        if key in self.recorded:
            return self._choose(key, self.recorded[key], "recorded")
        if not tuning_enabled():
            return self._choose(key, self.rule(g), "rule")
        if jax.process_count() > 1:
            # every process must compile the same program, and timings differ between them
            return self._choose(key, self.rule(g), "rule (several processes)")
        cached = self._read_cache().get(key)
        if cached is not None:
            return self._choose(key, Plan(*cached["plan"]), "cache", cached.get("ms"))
        if self.spent_s >= self.budget:
            return self._choose(key, self.rule(g), "rule (tuning budget spent)")
        t0 = time.perf_counter()
        ms: dict[str, dict[str, float]] = {}
        best: dict[str, str] = {}
        for pass_, forms in candidates(g).items():
            ms[pass_] = {f: round(1e3 * self.timer(pass_, f, g), 4) for f in forms}
            best[pass_] = min(ms[pass_], key=ms[pass_].get)
        self.spent_s += time.perf_counter() - t0
        plan = Plan(best["fwd"], best["dx"], best["dw"])
        self._write_cache(key, {"plan": list(plan), "ms": ms})
        return self._choose(key, plan, "tuned", ms)

    def _choose(self, key: str, plan: Plan, source: str, ms: dict | None = None) -> Plan:
        self.chosen[key] = {"plan": list(plan), "source": source,
                            **({"ms": ms} if ms else {})}
        return plan

    def level_dw(self, geos: tuple[Geometry, ...]) -> str:
        """How the weight gradient of one 3x3 stride-1 kernel over the inputs `geos` (a
        head's layer over the pyramid levels) runs: "wino" (one Winograd weight gradient
        over all of them) or "each" (every input's own plan, summed), timed against each
        other (`time_level_dw`: the layer's gradients) as the passes of
        one geometry are; the rule ("each") where tuning is off or its budget spent."""
        key = levels_key(geos)
        if key in self.chosen:
            return self.chosen[key]["level_dw"]
        if key in self.recorded:
            return self._choose_level(key, self.recorded[key], "recorded")
        if not tuning_enabled():
            return self._choose_level(key, "each", "rule")
        if jax.process_count() > 1:
            return self._choose_level(key, "each", "rule (several processes)")
        cached = self._read_cache().get(key)
        if cached is not None:
            return self._choose_level(key, cached["level_dw"], "cache", cached.get("ms"))
        plans = tuple(self.plan(g) for g in geos)  # "each" runs these: timed first
        if self.spent_s >= self.budget:
            return self._choose_level(key, "each", "rule (tuning budget spent)")
        t0 = time.perf_counter()
        ms = {f: round(1e3 * self.level_timer(f, geos, plans), 4)
              for f in conv_impl.LEVEL_DW_FORMS}
        self.spent_s += time.perf_counter() - t0
        best = min(ms, key=ms.get)
        self._write_cache(key, {"level_dw": best, "ms": ms})
        return self._choose_level(key, best, "tuned", ms)

    def _choose_level(self, key: str, form: str, source: str, ms: dict | None = None) -> str:
        self.chosen[key] = {"level_dw": form, "source": source, **({"ms": ms} if ms else {})}
        return form

    # ------------------------------------------------------------------ cache and record
    def _read_cache(self) -> dict[str, dict]:
        if self._cache is None:
            self._cache = _read_plans(self.cache_path)
        return self._cache

    def _write_cache(self, key: str, entry: dict) -> None:
        path = self.cache_path
        merged = {**_read_plans(path), **self._read_cache(), key: entry}  # others' too
        self._cache = merged
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_text(path, json.dumps(
                {"cpu": cpu_identity(), "jax": jax.__version__, "plans": merged},
                indent=1, sort_keys=True) + "\n")
        except OSError:
            pass  # a read-only home: the timing holds for this process only

    def start_run(self, workdir: str | Path | None = None) -> int:
        """A new training run in this process (a sweep trains its rows in one): its own
        tuning budget, no choices or records of earlier runs, then the plans of `workdir`'s
        record where given (a resume). Plans timed before stay in the cache. -> how many
        recorded plans were read."""
        self.recorded, self.chosen, self.spent_s = {}, {}, 0.0
        return 0 if workdir is None else self.load_recorded(workdir)

    def load_recorded(self, path: str | Path) -> int:
        """Plans of a run folder's record (RUN/conv_plans.json, or the folder): they take
        precedence over cache and timing. -> how many were read (0: no record)."""
        path = Path(path)
        if path.is_dir():
            path = path / RECORD_FILE
        plans = _read_plans(path)
        self.recorded.update({k: v["level_dw"] if "level_dw" in v else Plan(*v["plan"])
                              for k, v in plans.items()})
        for k in plans:  # the record wins over what this process chose before
            self.chosen.pop(k, None)
        return len(plans)

    def record(self, path: str | Path) -> Path | None:
        """Writes the plans chosen so far (with the recorded ones) into RUN/conv_plans.json;
        None when `auto` chose none (the model runs another conv_impl)."""
        path = Path(path)
        if path.is_dir():
            path = path / RECORD_FILE
        plans = {**{k: {**({"level_dw": v} if isinstance(v, str) else {"plan": list(v)}),
                        "source": "recorded"} for k, v in self.recorded.items()},
                 **self.chosen}
        if not plans:
            return None
        return atomic_write_text(path, json.dumps(
            {"cpu": cpu_identity(), "jax": jax.__version__, "plans": plans},
            indent=1, sort_keys=True) + "\n")

    def summary(self) -> str:
        """One line: how the plans of this run were chosen, and the tuning time."""
        text = []
        for what, kind in (("convolution shapes", "plan"),
                           ("shared-kernel weight gradients", "level_dw")):
            counts: dict[str, int] = {}
            for v in self.chosen.values():
                if kind in v:
                    counts[v["source"]] = counts.get(v["source"], 0) + 1
            if counts or kind == "plan":
                parts = ", ".join(f"{n} {src}" for src, n in sorted(counts.items()))
                text.append(f"{sum(counts.values())} {what} ({parts})")
        return (f"conv_impl=auto: {'; '.join(text)}; {self.spent_s:.1f} s of tuning "
                f"(cache {self.cache_path})")


def _read_plans(path: Path) -> dict[str, dict]:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    plans = data.get("plans") if isinstance(data, dict) else None
    if not isinstance(plans, dict):
        return {}
    ok = {}
    for key, v in plans.items():
        if (key.startswith("levels_") and isinstance(v, dict)
                and v.get("level_dw") in conv_impl.LEVEL_DW_FORMS):
            ok[key] = v
            continue
        plan = v.get("plan") if isinstance(v, dict) else None
        if (isinstance(plan, list) and len(plan) in (3, 4) and plan[0] in PASS_FORMS
                and plan[1] in PASS_FORMS and plan[2] in DW_FORMS):
            ok[key] = {**v, "plan": plan[:3]}
    return ok


TUNER = Tuner()  # every `auto` model on CPU asks it; each training run starts it afresh


def tuned_plan(g: Geometry) -> Plan:
    return TUNER.plan(g)


def tuned_level_dw(geos: tuple[Geometry, ...]) -> str:
    return TUNER.level_dw(geos)


conv_general_dilated_tuned = functools.partial(conv_impl.conv_general_dilated_planned,
                                               planner=tuned_plan, name="auto")
conv_levels_tuned = functools.partial(conv_impl.conv_levels_planned, planner=tuned_plan,
                                      level_dw=tuned_level_dw, name="auto")


def conv_general_dilated_for(impl: str) -> conv_impl.ConvGeneralDilated:
    """The callable `model.conv_impl` names: "auto" on CPU the tuned forms (above), "rule"
    the fitted rule without timing, the others as conv_impl.CONV_GENERAL_DILATED."""
    if conv_impl.resolve_conv_impl(impl) == "tuned":
        return conv_general_dilated_tuned
    return conv_impl.conv_general_dilated_for(impl)


def conv_levels_for(impl: str) -> Callable[..., list[jax.Array]] | None:
    """One kernel over several inputs (conv_impl.conv_levels_planned) for `model.conv_impl`:
    "auto" on CPU the tuned forms and weight-gradient choice; None for the others (the
    inputs then run one by one, as `conv_general_dilated_for(impl)`)."""
    if conv_impl.resolve_conv_impl(impl) == "tuned":
        return conv_levels_tuned
    return None
