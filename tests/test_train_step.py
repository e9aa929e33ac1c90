"""The train step (training/train_step.py) sharded over 2 simulated devices equals the
single-device step."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


SHARDED = textwrap.dedent("""
    import os, sys
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                               + " --xla_force_host_platform_device_count=2")
    import jax, numpy as np
    jax.config.update("jax_platforms", "cpu")
    from jax.sharding import NamedSharding, PartitionSpec as P
    from distinajax import config as config_lib
    from distinajax.anchors import AnchorGenerator
    from distinajax.losses import make_detection_loss
    from distinajax.matching import Matcher
    from distinajax.parallel import make_mesh, shard_batch
    from distinajax.optim import make_optimizer
    from distinajax.runs.state import create_train_state
    from distinajax.training.train_step import make_train_step
    assert jax.device_count() == 2
    cfg = config_lib.replace(config_lib.load_preset("tiny"), model={"norm": "batch"})
    tx, sched = make_optimizer(cfg.optim, 10)
    model, state = create_train_state(cfg, tx, jax.random.key(16))
    anchors = AnchorGenerator.from_config(cfg.anchors, cfg.model.levels)(cfg.data.canvas)
    step = make_train_step(model, tx, sched, make_detection_loss(cfg.loss), anchors.boxes,
                           Matcher.from_config(cfg.anchors), donate=False)
    rng = np.random.default_rng(16)
    h, w = cfg.data.canvas
    m = cfg.data.max_boxes
    x1 = rng.uniform(0, w - 60, (2, m)); y1 = rng.uniform(0, h - 40, (2, m))
    boxes = np.stack([x1, y1, x1 + rng.uniform(20, 60, (2, m)),
                      y1 + rng.uniform(20, 40, (2, m))], -1).astype(np.float32)
    valid = np.zeros((2, m), bool); valid[:, :3] = True
    batch = {"image": rng.normal(size=(2, h, w, 3)).astype(np.float32), "boxes": boxes,
             "labels": rng.integers(0, 8, (2, m)).astype(np.int32),
             "distances": rng.uniform(5, 60, (2, m)).astype(np.float32), "box_valid": valid,
             "ignore_boxes": np.zeros((2, 8, 4), np.float32),
             "ignore_valid": np.zeros((2, 8), bool), "valid": np.ones((2,), bool)}
    single, m1 = step(state, {k: jax.device_put(v, jax.devices()[0]) for k, v in batch.items()})
    mesh = make_mesh()
    rep = jax.device_put(state, NamedSharding(mesh, P()))
    sharded, m2 = step(rep, shard_batch(batch, mesh))
    assert len(sharded.params["fpn"]["P3_1"]["kernel"].sharding.device_set) == 2
    print("LOSS", float(m1["loss"]), float(m2["loss"]))
    diffs = [float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
             for a, b in zip(jax.tree.leaves(single), jax.tree.leaves(sharded))]
    print("MAXDIFF", max(diffs))
""")


def test_sharded_step_equals_single_device_step():
    out = subprocess.run([sys.executable, "-c", SHARDED], capture_output=True, text=True,
                         cwd=ROOT, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    line = next(ln for ln in out.stdout.splitlines() if ln.startswith("LOSS"))
    l1, l2 = (float(x) for x in line.split()[1:])
    assert l1 == pytest.approx(l2, rel=1e-5)
    maxdiff = float(next(ln for ln in out.stdout.splitlines()
                         if ln.startswith("MAXDIFF")).split()[1])
    assert maxdiff < 1e-5
