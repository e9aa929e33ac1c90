"""Where a train step's time goes, stage by stage, beside PyTorch's: the step cut after the
backbone, after the FPN and after the heads, and the whole step.

Each cut is the forward and backward of the mean square of that stage's outputs (C3-C5, then
P3-P7, then the heads' outputs), so the difference between two cuts is what one stage costs
in both passes and the last difference is the loss, the anchor matching and the optimiser.
JAX's cuts are the model's own program (its stages' outputs captured with Flax's
`capture_intermediates`, XLA dropping whatever they do not need), compiled as the train
step is (bench_model.Setup's options); the four programs run in turns in one process, as do
PyTorch's (`torch_reference.py --train-stages`, the same architecture; `--torch-variant`:
float32, or bfloat16 under autocast, `-cl` in channels_last). `--repeat N` alternates the two
sides N times, so that a change in the machine's speed reaches both.

    .venv/bin/python benchmarks/bench_stages.py --depths 18 50 --rounds 8 --repeat 2 \
        --set model.dtype=bfloat16 --torch-python /tmp/torchvenv/bin/python \
        --torch-variant bfloat16-cl --out /tmp/stages.json
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import bench_model as bm
import jax
import jax.numpy as jnp

from distinajax import config as config_lib
from distinajax.models.distinanet import build_model
from distinajax.runtime import RuntimeOptions

HERE = Path(__file__).resolve().parent
STAGES = ("backbone", "+ FPN", "+ heads", "train step")
PARTS = ("backbone", "FPN", "heads", "loss, matching, optimiser")
CUTS = {"backbone": ("backbone",), "+ FPN": ("fpn",)}


class Cut:
    """The forward and backward of one cut of `setup`'s model (CUTS; "+ heads": every
    output), with its parameters and batch statistics: `train_once()` as Setup's."""

    def __init__(self, setup: bm.Setup, cfg, stage: str, options):
        model = build_model(cfg.model)
        state, image = setup.state, setup.batch["image"]
        rest = jax.tree.map(jnp.copy, {k: v for k, v in state.variables().items()
                                       if k != "params"})
        names = CUTS.get(stage)

        def loss(params, image):
            kw = {"mutable": [*rest, "intermediates"]}
            if names:
                kw["capture_intermediates"] = lambda m, method: (
                    method == "__call__" and m.name in names and m.scope.path == (m.name,))
            out, aux = model.apply({"params": params, **rest}, image, train=True, **kw)
            if names:
                out = [aux["intermediates"][n]["__call__"] for n in names]
            return sum(jnp.mean(v.astype(jnp.float32) ** 2) for v in jax.tree.leaves(out))

        # copies: the train step donates (and so deletes) the state it was given
        self.params = jax.tree.map(jnp.copy, state.params)
        self.image = image
        self.fn = jax.jit(jax.grad(loss), compiler_options=options).lower(
            state.params, image).compile()

    def train_once(self):
        return self.fn(self.params, self.image)


def torch_side(args, depth: int, canvas: str) -> dict[str, list[float]]:
    """One `torch_reference.py --train-stages` process -> seconds per stage."""
    variant = args.torch_variant
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "stages.json"
        cmd = [args.torch_python, str(HERE / "torch_reference.py"), "--train-stages",
               "--depths", str(depth), "--canvas", canvas, "--batch", str(args.batch),
               "--runs", str(args.rounds), "--threads", str(args.threads),
               "--omp-wait-policy", "ACTIVE", "--dtype", variant.removesuffix("-cl"),
               "--out", str(out)]
        if variant.endswith("-cl"):
            cmd.append("--channels-last")
        if subprocess.run(cmd, stdout=sys.stderr).returncode:
            raise SystemExit(f"{' '.join(cmd[:3])} failed (its output is above); "
                             "--torch-python needs torch and torchvision")
        return json.loads(out.read_text())["rows"][0]["train_stages_s"]


def table(jax_s: dict[str, list[float]], torch_s: dict[str, list[float]] | None) -> str:
    """Markdown: each stage's cost (the difference of two cuts' medians), both sides."""
    def parts(times):  # each stage, then the whole step, ms
        med = [1e3 * statistics.median(times[s]) for s in STAGES]
        return [b - a for a, b in zip([0.0, *med[:-1]], med, strict=True)] + [med[-1]]

    j = parts(jax_s)
    t = parts(torch_s) if torch_s else None
    head = "| stage | JAX ms |" + (" PyTorch ms | JAX - PyTorch | JAX / PyTorch |" if t else "")
    rows = [head, "|---" * (head.count("|") - 1) + "|"]
    for i, name in enumerate([*PARTS, "train step"]):
        a = j[i]
        row = f"| {name} | {a:.1f} |"
        if t:
            b = t[i]
            ratio = f"{a / b:.2f}x" if a > 0 and b > 0 else ""  # noise can make a part < 0
            row += f" {b:.1f} | {a - b:+.1f} | {ratio} |"
        rows.append(row)
    return "\n".join(rows)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    bm.add_step_arguments(p, rounds=8)
    p.add_argument("--conv-impl", default="auto")
    p.add_argument("--repeat", type=int, default=1, help="JAX then PyTorch, this many times")
    p.add_argument("--torch-python", default="", help="a Python with torch + torchvision")
    p.add_argument("--torch-variant", default="float32",
                   choices=["float32", "float32-cl", "bfloat16", "bfloat16-cl"])
    p.add_argument("--threads", type=int, default=os.cpu_count(), help="PyTorch threads")
    args = p.parse_args()
    canvas = tuple(int(v) for v in args.canvas.lower().split("x"))
    records = []

    def bench(depth: int) -> dict:
        cfg = config_lib.replace(bm.base_config(args),
                                 model={"depth": depth, "conv_impl": args.conv_impl},
                                 data={"canvas": canvas}, train={"batch_size": args.batch})
        batch = jax.device_put(bm.synthetic_batch(cfg, args.batch))
        step = bm.Setup(cfg, args.conv_impl, batch, False, 300)
        # the train step's compiler options (make_train_step's), as train.py's runtime
        options = RuntimeOptions.from_env().compiler_options("train", dtype=cfg.model.dtype)
        programs = {s: Cut(step, cfg, s, options) for s in STAGES[:-1]}
        programs["train step"] = step
        jax_s: dict[str, list[float]] = {s: [] for s in STAGES}
        torch_s: dict[str, list[float]] | None = {s: [] for s in STAGES} \
            if args.torch_python else None
        for _ in range(args.repeat):
            times, _ = bm.time_alternating(programs, args.rounds)
            for s in STAGES:
                jax_s[s] += times[s]
            if torch_s is not None:
                for s, v in torch_side(args, depth, args.canvas).items():
                    torch_s[s] += v
        rec = {"depth": depth, "canvas": list(canvas), "batch": args.batch,
               "dtype": cfg.model.dtype, "conv_impl": args.conv_impl,
               "torch_variant": args.torch_variant if torch_s else None,
               "jax_s": jax_s, "torch_s": torch_s, "table": table(jax_s, torch_s)}
        records.append(rec)
        return rec

    bm.run_depths(args, bench, lambda r: (
        f"ResNet-{r['depth']} {args.canvas} batch {r['batch']} {r['dtype']} "
        f"(PyTorch: {r['torch_variant']}), medians of {args.rounds * args.repeat} steps:\n"
        f"{r['table']}"))


if __name__ == "__main__":
    from distinajax.memory import restart_with_hugepages

    restart_with_hugepages()  # as train.py runs: XLA's buffers on transparent huge pages
    main()
