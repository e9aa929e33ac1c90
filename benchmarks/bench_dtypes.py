"""float32 against bfloat16 train steps of one model, alternating in one process.

`bench_model.py --dtype float32 bfloat16` measures the dtypes one after the other, so a
load change between them moves the ratio; here both steps are compiled first and then run
in turns (float32, bfloat16, bfloat16, float32, ...), the ratio being the one to read
(`model.dtype=bfloat16` pays where it is below 1). Same model, batch and compiler choices
as bench_model.py (its `Setup`); `model.conv_impl` applies to both.

    .venv/bin/python benchmarks/bench_dtypes.py --depths 18 50 --canvas 320x1024 \
        --rounds 10 --out /tmp/bench_dtypes.json
"""

from __future__ import annotations

import argparse
import statistics

import bench_model as bm
import jax

from distinajax import config as config_lib

DTYPES = ("float32", "bfloat16")


def bench_depth(depth: int, canvas: tuple[int, int], batch: int, impl: str, rounds: int,
                args: argparse.Namespace) -> dict:
    setups = {}
    for dtype in DTYPES:
        cfg = config_lib.replace(bm.base_config(args), model={"depth": depth, "dtype": dtype},
                                 data={"canvas": canvas}, train={"batch_size": batch})
        setups[dtype] = bm.Setup(cfg, impl, jax.device_put(bm.synthetic_batch(cfg, batch)),
                                 False, 300)
    times, load = bm.time_alternating(setups, rounds)
    med = {d: statistics.median(t) for d, t in times.items()}
    return {"depth": depth, "canvas": list(canvas), "batch": batch, "conv_impl": impl,
            "train_s": times, "median_s": med, "bf16_over_f32": med["bfloat16"] / med["float32"],
            "load": load}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    bm.add_step_arguments(p)
    p.add_argument("--conv-impl", default="auto")
    args = p.parse_args()
    canvas = tuple(int(v) for v in args.canvas.lower().split("x"))
    def describe(rec: dict) -> str:
        m = rec["median_s"]
        return (f"ResNet-{rec['depth']} {args.canvas} batch {args.batch} {args.conv_impl}: "
                f"train step float32 {m['float32']:.3f} s, bfloat16 {m['bfloat16']:.3f} s "
                f"(bfloat16 / float32 {rec['bf16_over_f32']:.2f}; medians of {args.rounds}, "
                f"load {rec['load'][0][0]:.2f} -> {rec['load'][1][0]:.2f})")

    bm.run_depths(args, lambda depth: bench_depth(depth, canvas, args.batch, args.conv_impl,
                                                  args.rounds, args), describe)


if __name__ == "__main__":
    from distinajax.memory import restart_with_hugepages

    restart_with_hugepages()  # as train.py runs: XLA's buffers on transparent huge pages
    main()
