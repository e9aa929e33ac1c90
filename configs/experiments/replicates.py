"""Replicates of the ablation base row: the sweep's noise floor, and bfloat16 compute.

Command:  python -m distinajax.sweep table4 --scale quick \\
              --rows "BaseConv,BaseConv init_seed=17,BaseConv init_seed=18,BaseConv bfloat16" \\
              --extra configs/experiments/replicates.py --out runs/sweeps_replicates
          python -m distinajax.sweep table4 --scale quick \\
              --rows "BaseConv auto,BaseConv bfloat16 auto,BaseConv bfloat16 matmul" \\
              --extra configs/experiments/replicates.py --out runs/sweeps_replicates
Expected: the BaseConv row again with other init/data-order seeds (`train.init_seed`; the
data, split and generated scenes stay those of seed 16): their spread is how far apart two
rows of a table land by chance alone at this scale. The bfloat16 row (parameters float32)
shows what the low-precision compute mode does to the metrics (docs/results.md). The paper
ran each row once, so these rows carry no paper values (None: "–" in the paper columns); the
BaseConv row itself keeps Table IV's.
"""

from __future__ import annotations


def get_rows() -> list[tuple[str, dict, None]]:
    """(name, overrides, paper=None) rows added to Table IV's by `--extra`."""
    rows = [(f"BaseConv init_seed={s}", {"train": {"init_seed": s}}, None) for s in (17, 18)]
    rows.append(("BaseConv bfloat16", {"model": {"dtype": "bfloat16"}}, None))
    # The per-shape product convolutions: float32 auto must land where xla does;
    # bfloat16 with matmul runs all convolution work as bf16 x bf16 -> f32 products.
    rows.append(("BaseConv auto", {"model": {"conv_impl": "auto"}}, None))
    for impl in ("auto", "matmul"):
        rows.append((f"BaseConv bfloat16 {impl}",
                     {"model": {"dtype": "bfloat16", "conv_impl": impl}}, None))
    return rows
