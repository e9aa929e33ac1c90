"""What one convolution form buys in the whole train step: auto's tuned plans against the same
plans without it, both compiled first and then run alternating in one process.

The second step's planner takes the tuner's plan for each convolution and, in every pass
whose chosen form is one of `--without`, the next fastest of that pass's own timings (the
tuner's cache holds every candidate's). So the two programs differ only where the form was
chosen, and a load change on the machine moves both alike.

    .venv/bin/python benchmarks/bench_forms.py --depths 18 50 --without wino --rounds 8 \
        --set model.dtype=bfloat16 --out /tmp/bench_forms.json

`--without levels` keeps every pass's form and drops only the heads' one weight gradient over
all pyramid levels (conv_impl.conv_levels_planned): each level's own, summed, instead.

Prints the medians and their ratio (with / without: below 1 where the form pays) and how many
convolution passes changed; the JSON holds every step's time and the CPU.
"""

from __future__ import annotations

import argparse
import statistics

import bench_model as bm
import jax

from distinajax import config as config_lib
from distinajax.models import conv_tuner
from distinajax.models.conv_impl import Geometry, Plan

PASSES = ("fwd", "dx", "dw")


class WithoutForms:
    """A planner: `tuner`'s plan with each pass chosen among `drop` replaced by the fastest
    other form of that pass's timings (the pass is left as it is where none were kept)."""

    def __init__(self, tuner: conv_tuner.Tuner, drop: set[str]):
        self.tuner, self.drop = tuner, drop
        self.changed: dict[str, list[str]] = {}  # geometry -> ["fwd wino -> xla", ...]

    def plan(self, g: Geometry) -> Plan:
        plan = self.tuner.plan(g)
        key = conv_tuner.geometry_key(g)
        ms = self.tuner.chosen[key].get("ms") or {}
        forms = list(plan)
        for i, pass_ in enumerate(PASSES):
            if forms[i] not in self.drop or not ms.get(pass_):
                continue
            rest = {f: t for f, t in ms[pass_].items() if f not in self.drop}
            if rest:
                new = min(rest, key=rest.get)
                self.changed.setdefault(key, []).append(f"{pass_} {forms[i]} -> {new}")
                forms[i] = new
        return Plan(*forms)

    def level_dw(self, geos: tuple[Geometry, ...]) -> str:
        """The tuner's choice for a head layer's weight gradient over the levels, "each"
        where "levels" (the one Winograd weight gradient over all levels) is dropped."""
        form = self.tuner.level_dw(geos)
        if form == "wino" and "levels" in self.drop:
            key = conv_tuner.levels_key(geos)
            self.changed.setdefault(key, []).append("dw over the levels wino -> each")
            return "each"
        return form


def bench_depth(depth: int, args: argparse.Namespace) -> dict:
    canvas = tuple(int(v) for v in args.canvas.lower().split("x"))
    cfg = config_lib.replace(bm.base_config(args), model={"depth": depth},
                             data={"canvas": canvas}, train={"batch_size": args.batch})
    batch = jax.device_put(bm.synthetic_batch(cfg, args.batch))
    tuner = conv_tuner.TUNER
    tuner.start_run()
    setups = {"with": bm.Setup(cfg, "auto", batch, False, 300)}
    without = WithoutForms(tuner, set(args.without))
    conv_tuner.TUNER = without  # type: ignore[assignment]  # tuned_plan asks it
    try:
        setups["without"] = bm.Setup(cfg, "auto", batch, False, 300)
    finally:
        conv_tuner.TUNER = tuner
    times, load = bm.time_alternating(setups, args.rounds)
    med = {n: statistics.median(t) for n, t in times.items()}
    return {"depth": depth, "canvas": list(canvas), "batch": args.batch,
            "dtype": cfg.model.dtype, "without": sorted(without.drop),
            "changed": without.changed, "tuning": tuner.summary(), "train_s": times,
            "median_s": med, "with_over_without": med["with"] / med["without"],
            "load": load}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    bm.add_step_arguments(p, rounds=8)
    p.add_argument("--without", nargs="+", default=["wino"],
                   help="forms the second step may not use (conv_impl.PASS_FORMS / DW_FORMS; "
                        "'levels': the heads' weight gradient over all levels at once)")
    args = p.parse_args()
    def describe(rec: dict) -> str:
        m, n = rec["median_s"], sum(len(v) for v in rec["changed"].values())
        return (f"ResNet-{rec['depth']} {args.canvas} batch {args.batch} {rec['dtype']}: "
                f"train step {m['with']:.3f} s with, {m['without']:.3f} s without "
                f"{'/'.join(args.without)} ({rec['with_over_without']:.3f}x; {n} passes of "
                f"{len(rec['changed'])} shapes changed; medians of {args.rounds}, load "
                f"{rec['load'][0][0]:.2f} -> {rec['load'][1][0]:.2f})\n  {rec['tuning']}")

    bm.run_depths(args, lambda depth: bench_depth(depth, args), describe)


if __name__ == "__main__":
    from distinajax.memory import restart_with_hugepages

    restart_with_hugepages()  # as train.py runs: XLA's buffers on transparent huge pages
    main()
