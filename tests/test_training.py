"""The training loop on the tiny config: trains, validates, early-stops, stops on NaN,
resumes exactly after SIGKILL, and shards over 2 simulated devices identically."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from distinajax import config as config_lib
from distinajax.evaluation.runner import restore_run
from distinajax.training.logs import read_metrics
from distinajax.training.loop import NonFiniteLossError, train_and_evaluate

ROOT = Path(__file__).resolve().parents[1]


def _cfg(base, **train):
    return config_lib.replace(base, train=train)


def _leaves(state) -> list[np.ndarray]:
    return [np.asarray(x) for x in jax.tree.leaves(state.params)]


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory, tiny_config):
    """An uninterrupted 8-step run with checkpoints every 2 steps and validation at 4 and 8."""
    cfg = _cfg(tiny_config, max_steps=8, eval_every_steps=4, checkpoint_every_steps=2)
    workdir = tmp_path_factory.mktemp("reference_run")
    summary = train_and_evaluate(cfg, workdir, log=lambda s: None)
    return cfg, workdir, summary


def test_run_directory_has_everything(reference_run):
    cfg, workdir, summary = reference_run
    assert summary["steps"] == 8
    assert config_lib.load(workdir / "config.json") == cfg
    recs = read_metrics(workdir / "metrics.jsonl")
    train = [r for r in recs if "train/loss" in r]
    val = [r for r in recs if "val/mae" in r]
    assert [r["step"] for r in val] == [4, 8]
    assert all(np.isfinite(r["train/loss"]) for r in train)
    for key in ("train/cls", "train/box", "train/distance", "train/grad_norm",
                "train/learning_rate", "train/images_per_s"):
        assert key in train[-1]
    for key in ("val/loss", "val/mae", "val/rmse", "val/mre", "val/rmsle", "val/anchor_recall"):
        assert key in val[-1]
    assert (workdir / "training_curves.png").stat().st_size > 1000
    assert list((workdir / "tensorboard").iterdir())
    best = json.loads((workdir / "checkpoints" / "best.json").read_text())
    assert best["step"] in (4, 8)
    # latest and best are both kept, whatever the best is
    steps = sorted(int(p.name) for p in (workdir / "checkpoints").iterdir() if p.name.isdigit())
    assert 8 in steps and best["step"] in steps


def test_same_config_same_losses(reference_run, tmp_path):
    cfg, workdir, _ = reference_run
    again = _cfg(cfg, max_steps=4, eval_every_steps=4, checkpoint_every_steps=0)
    train_and_evaluate(again, tmp_path, log=lambda s: None)
    first = [r["train/loss"] for r in read_metrics(workdir / "metrics.jsonl")
             if "train/loss" in r and r["step"] <= 4]
    second = [r["train/loss"] for r in read_metrics(tmp_path / "metrics.jsonl")
              if "train/loss" in r]
    assert first == second  # bitwise: same seed, same data order, same augmentation


def test_resume_after_sigkill_matches_uninterrupted(reference_run, tmp_path):
    cfg, ref_dir, _ = reference_run
    workdir = tmp_path / "killed"
    workdir.mkdir()
    # Slow the process down between steps so the kill lands mid-run, not after the end.
    cfg_file = workdir / "preset.py"
    config_lib.save(cfg, workdir / "resolved.json")
    cfg_file.write_text(textwrap.dedent(f"""
        from distinajax import config as config_lib
        def get_config():
            return config_lib.load({str(workdir / 'resolved.json')!r})
    """))
    env = dict(os.environ, DISTINAJAX_STEP_DELAY="0.5", JAX_PLATFORMS="cpu")
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "train.py"), "--config", str(cfg_file), "--workdir",
         str(workdir / "run"), "--no-eval"],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=ROOT,
    )
    ckpt_dir = workdir / "run" / "checkpoints"
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        done = [p for p in ckpt_dir.glob("*") if p.name.isdigit()] if ckpt_dir.exists() else []
        if any(int(p.name) >= 4 for p in done):
            break
        time.sleep(0.05)
    assert proc.poll() is None, proc.stdout.read().decode()[-3000:]
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    out = proc.stdout.read().decode()
    steps_before = sorted(int(p.name) for p in ckpt_dir.iterdir() if p.name.isdigit())
    assert max(steps_before) < 8, out[-2000:]

    summary = train_and_evaluate(cfg, workdir / "run", resume=True, log=lambda s: None)
    assert summary["steps"] == 8
    _, _, resumed, _ = restore_run(workdir / "run", "latest")
    _, _, reference, _ = restore_run(ref_dir, "latest")
    for a, b in zip(_leaves(resumed), _leaves(reference), strict=True):
        np.testing.assert_array_equal(a, b)


def test_corrupt_latest_checkpoint_falls_back(reference_run, tmp_path, capsys):
    cfg, ref_dir, _ = reference_run
    import shutil

    run = tmp_path / "run"
    shutil.copytree(ref_dir, run)
    latest = run / "checkpoints" / "8"
    for f in latest.rglob("*"):
        if f.is_file() and f.stat().st_size > 0 and "state" in f.parts:
            f.write_bytes(b"garbage")
    summary = train_and_evaluate(cfg, run, resume=True, log=lambda s: None)
    out = capsys.readouterr().out
    assert "corrupt or partial" in out and "step 8" in out
    assert summary["steps"] == 8  # resumed at the previous checkpoint (6) and redid 2 steps


def test_early_stopping(tiny_config, tmp_path):
    # The anchor recall depends on the ground truth and the anchors only, never on the
    # model: as a "min" metric it cannot improve after the first validation.
    cfg = _cfg(tiny_config, max_steps=40, eval_every_steps=2, patience=2,
               early_stop_metric="val/anchor_recall", early_stop_mode="min")
    summary = train_and_evaluate(cfg, tmp_path, log=lambda s: None)
    assert summary["stopped_early"]
    assert summary["steps"] == 6  # validations at 2 (best), 4, 6 (two without improvement)
    assert summary["best"]["best_step"] == 2


def nan_distance_loss(pred, target):
    return (pred - target) * np.nan


def test_nonfinite_loss_stops_and_names_the_term(tiny_config, tmp_path):
    cfg = _cfg(tiny_config, max_steps=4, log_every=1)
    with pytest.raises(NonFiniteLossError, match=r"step 1: .*distance"):
        train_and_evaluate(cfg, tmp_path / "a", distance_loss=nan_distance_loss,
                           log=lambda s: None)
    cfg = _cfg(tiny_config, max_steps=2, log_every=1, skip_nonfinite=True,
               eval_every_steps=0)
    summary = train_and_evaluate(cfg, tmp_path / "b", distance_loss=nan_distance_loss,
                                 log=lambda s: None)
    assert summary["skipped_steps"] == 2


def test_batch_not_dividing_devices_is_a_clear_error(tiny_config, tmp_path):
    from distinajax.training.loop import _check_batch

    _check_batch(2, "train.batch_size")  # 1 device: anything divides
    code = textwrap.dedent("""
        import os
        os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
        import jax
        jax.config.update("jax_platforms", "cpu")
        from distinajax.config import ConfigError
        from distinajax.training.loop import _check_batch
        try:
            _check_batch(3, "train.batch_size")
        except ConfigError as e:
            print("ERR", e)
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, timeout=120)
    assert "does not divide over 2 devices" in out.stdout, out.stderr[-2000:]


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
    from distinajax.training.loop import make_mesh, shard_batch
    from distinajax.training.optim import make_optimizer
    from distinajax.training.state import create_train_state
    from distinajax.training.step import make_train_step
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
