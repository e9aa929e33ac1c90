"""The training loop (training/loop.py) on the tiny config: trains, validates, early-stops,
stops on NaN, resumes exactly after SIGKILL (the sharded step: test_train_step.py)."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np
import pytest

from distinajax import config as config_lib
from distinajax.runs.folder import restore_run, restore_train_state
from distinajax.training.logs import read_metrics
from distinajax.training.loop import NonFiniteLossError, train_and_evaluate

ROOT = Path(__file__).resolve().parents[1]


def _cfg(base, **train):
    return config_lib.replace(base, train=train)


def _leaves(state: dict) -> list[np.ndarray]:
    return [np.asarray(x) for x in jax.tree.leaves(state["params"])]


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
    from distinajax.runs.checkpoint import Checkpointer

    ck = Checkpointer(workdir / "checkpoints", metric=cfg.train.early_stop_metric)
    best = ck.best()
    ck.close()
    vals = {r["step"]: r[cfg.train.early_stop_metric] for r in val}
    assert best["metric"] == "val/mAP" and best["step"] == max(vals, key=lambda k: (vals[k], -k))
    assert not (workdir / "checkpoints" / "best.json").exists()  # one record: orbax's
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


def test_corrupt_latest_checkpoint_falls_back(reference_run, tmp_path, capsys):
    cfg, ref_dir, _ = reference_run
    import shutil

    run = tmp_path / "run"
    shutil.copytree(ref_dir, run)
    latest = run / "checkpoints" / "8"
    for f in latest.rglob("*"):
        if f.is_file() and f.stat().st_size > 0 and "variables" in f.parts:
            f.write_bytes(b"garbage")
    summary = train_and_evaluate(cfg, run, resume=True, log=lambda s: None)
    out = capsys.readouterr().out
    assert "corrupt or partial" in out and "step 8" in out
    assert summary["steps"] == 8  # resumed at the previous checkpoint (6) and redid 2 steps


def test_resume_of_a_finished_run_says_so_and_changes_nothing(reference_run, tmp_path):
    """Before, a resume of a finished run trained no step and rewrote summary.json with
    an empty last_validation and no compile time."""
    import shutil

    cfg, ref_dir, ref_summary = reference_run
    run = tmp_path / "run"
    shutil.copytree(ref_dir, run)
    before = {p.relative_to(run): p.read_bytes() for p in run.rglob("*")
              if p.is_file() and p.name != "train.lock"}
    lines: list[str] = []
    summary = train_and_evaluate(None, run, resume=True, log=lines.append)
    assert summary["already_finished"] and summary["steps"] == 8
    assert summary["last_validation"] == json.loads(json.dumps(
        ref_summary["last_validation"], default=str))
    assert any("already finished" in line and "nothing changed" in line for line in lines)
    after = {p.relative_to(run): p.read_bytes() for p in run.rglob("*")
             if p.is_file() and p.name != "train.lock"}
    assert after == before  # (a longer run going on from there: test_sigint_then_...)


def test_evaluate_during_training_reads_the_latest_complete_step_and_writes_only_its_own(
        reference_run, tmp_path):
    """evaluate.py on a folder that train.py holds (lock taken, a step half-written):
    the latest complete checkpoint is evaluated and nothing but eval_test/ is written."""
    import shutil

    from distinajax.evaluation.runner import evaluate_run
    from distinajax.runs.run_folder import RunFolder

    _, ref_dir, _ = reference_run
    run = tmp_path / "run"
    shutil.copytree(ref_dir, run)
    shutil.rmtree(run / "eval_test", ignore_errors=True)
    partial = run / "checkpoints" / "10.orbax-checkpoint-tmp-1700000000"
    (partial / "variables").mkdir(parents=True)
    (partial / "variables" / "half").write_bytes(b"\0" * 100)
    before = {p.relative_to(run): p.read_bytes() for p in run.rglob("*") if p.is_file()}
    trainer = RunFolder(run)
    trainer.acquire(log=lambda s: None)
    try:
        results = evaluate_run(run, checkpoint="latest", split="test", log=lambda s: None)
    finally:
        trainer.release()
    assert results["run"]["step"] == 8
    after = {p.relative_to(run): p.read_bytes() for p in run.rglob("*") if p.is_file()}
    new = sorted(str(p) for p in set(after) - set(before))
    assert new and all(p.startswith("eval_test/") for p in new), new
    lock = Path("train.lock")
    assert {k: v for k, v in after.items() if k in before and k != lock} == {
        k: v for k, v in before.items() if k != lock}


def test_a_new_run_that_fails_in_setup_leaves_no_split_for_a_rerun_to_obey(tiny_config,
                                                                            tmp_path):
    """A start that failed after the split was read (here: a missing weights file) used to
    leave the split files in the run folder; a corrected rerun with another data.split_dir
    then trained on the new split and evaluate.py tested on the old one."""
    from distinajax.data.splits import read_split, write_split

    run = tmp_path / "run"
    bad = config_lib.replace(tiny_config, model={"backbone_weights": str(tmp_path / "no.npz")})
    with pytest.raises(Exception, match="no.npz"):
        train_and_evaluate(_cfg(bad, max_steps=2), run, log=lambda s: None)
    # nothing left: the folder it created is gone with the split files (and no config.json)
    assert not run.exists()
    # the corrected rerun with its own split: the run records that one
    root = Path(tiny_config.data.root)
    ids = sorted(p.stem for p in (root / "label_2").glob("*.txt"))
    split = {"train": ids[:16], "val": ids[16:20], "test": ids[20:]}
    write_split(tmp_path / "split", split)
    from distinajax.training.loop import setup_run

    good = config_lib.replace(tiny_config, data={"split_dir": str(tmp_path / "split")})
    setup_run(_cfg(good, max_steps=2), run, resume=False, overwrite=False, distance_loss=None,
              log=lambda s: None).close()  # what the run records is decided in setup
    assert read_split(run, "test") == split["test"]


def test_resume_before_the_first_checkpoint_loads_the_pretrained_weights(reference_run,
                                                                          tmp_path):
    """A run killed before its first checkpoint has config.json and no checkpoint. --resume
    then starts it as a new run of that config would: with model.backbone_weights loaded,
    not a random backbone (the paper preset's frozen BatchNorm would then be an identity)."""
    from distinajax.training.loop import restore_run_state, setup_run

    cfg, ref_dir, _ = reference_run
    _, _, ref_vars, _ = restore_run(ref_dir, "best")  # what a run folder as weights gives
    cfg = config_lib.replace(cfg, model={"backbone_weights": str(ref_dir)})
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    config_lib.save(cfg, run_dir / "config.json")
    logs: list[str] = []
    run = setup_run(None, run_dir, resume=True, overwrite=False, distance_loss=None,
                    log=logs.append)
    fresh = [np.asarray(x) for x in jax.tree.leaves(run.state.params["backbone"])]
    ref = [np.asarray(x) for x in jax.tree.leaves(ref_vars["params"]["backbone"])]
    assert not all(np.array_equal(a, b) for a, b in zip(fresh, ref, strict=True))
    assert restore_run_state(run) == 0
    got = [np.asarray(x) for x in jax.tree.leaves(run.state.params["backbone"])]
    assert all(np.array_equal(a, b) for a, b in zip(got, ref, strict=True))
    assert any("no usable checkpoint" in line and "as a new run" in line for line in logs)
    # and a config a new run would refuse is refused here too, saying why
    frozen = config_lib.replace(cfg, model={"backbone_weights": "", "norm": "frozen"})
    bad_dir = tmp_path / "frozen"
    bad_dir.mkdir()
    config_lib.save(frozen, bad_dir / "config.json")
    run = setup_run(None, bad_dir, resume=True, overwrite=False, distance_loss=None,
                    log=lambda s: None)
    with pytest.raises(config_lib.ConfigError, match="no checkpoint to continue from"):
        restore_run_state(run)
    run.ckpt.close()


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
    with pytest.raises(NonFiniteLossError, match=r"step 1: .*distance.*no checkpoint was "
                       "saved before it"):
        train_and_evaluate(cfg, tmp_path / "a", distance_loss=nan_distance_loss,
                           log=lambda s: None)
    cfg = _cfg(tiny_config, max_steps=2, log_every=1, skip_nonfinite=True,
               eval_every_steps=0)
    summary = train_and_evaluate(cfg, tmp_path / "b", distance_loss=nan_distance_loss,
                                 log=lambda s: None)
    assert summary["skipped_steps"] == 2


def test_batch_not_dividing_devices_is_a_clear_error(tiny_config, tmp_path):
    from distinajax.parallel import check_batch_divides as _check_batch

    _check_batch(2, "train.batch_size")  # 1 device: anything divides
    code = textwrap.dedent("""
        import os
        os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
        import jax
        jax.config.update("jax_platforms", "cpu")
        from distinajax.config import ConfigError
        from distinajax.parallel import check_batch_divides as _check_batch
        try:
            _check_batch(3, "train.batch_size")
        except ConfigError as e:
            print("ERR", e)
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, timeout=120)
    assert "does not divide over 2 devices" in out.stdout, out.stderr[-2000:]


def _preset_for(cfg, folder: Path) -> Path:
    """A preset file that returns `cfg`, so train.py can run it in a subprocess."""
    config_lib.save(cfg, folder / "resolved.json")
    path = folder / "preset.py"
    path.write_text(textwrap.dedent(f"""
        from distinajax import config as config_lib
        def get_config():
            return config_lib.load({str(folder / 'resolved.json')!r})
    """))
    return path


def _train_until(args: list[str], ready: Callable[[], bool], what: str) -> subprocess.Popen:
    """Starts train.py and freezes it (SIGSTOP) as soon as `ready()`: whatever signal the
    caller sends next lands at that instant, however fast the steps are. (No slowed-down
    step: a host callback in the step would keep it out of the compilation cache.)"""
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "train.py"), *args], stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True, cwd=ROOT, env=dict(os.environ, JAX_PLATFORMS="cpu"))
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None and not ready():
        time.sleep(0.005)
    if proc.poll() is not None or not ready():
        out, err = proc.communicate(timeout=60)
        pytest.fail(f"train.py ended (or timed out) before {what}:\n{out[-2000:]}\n{err[-2000:]}")
    proc.send_signal(signal.SIGSTOP)
    return proc


def _steps(ckpt_dir: Path) -> list[int]:
    if not ckpt_dir.exists():
        return []
    return sorted(int(p.name) for p in ckpt_dir.iterdir() if p.name.isdigit())


def _signal_after_checkpoint_2(cfg, folder: Path, sig: int) -> int:
    """Trains `cfg` into folder/run, sends `sig` once checkpoint 2 exists and checks the
    clean stop: exit 128 + sig, no traceback, one `train.py: stopped: interrupted (NAME)`
    line with the resume command, and a checkpoint at the step it names (returned)."""
    ckpts = folder / "run" / "checkpoints"
    args = ["--config", str(_preset_for(cfg, folder)), "--workdir", str(folder / "run"),
            "--no-eval"]
    proc = _train_until(args, lambda: 2 in _steps(ckpts), "checkpoint 2")
    proc.send_signal(sig)
    proc.send_signal(signal.SIGCONT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + sig, (out[-2000:], err[-2000:])
    assert "Traceback" not in err and "Traceback" not in out
    line = [ln for ln in err.splitlines() if "interrupted" in ln]
    assert len(line) == 1 and "--resume" in line[0], err[-2000:]
    assert line[0].startswith(f"train.py: stopped: interrupted ({signal.Signals(sig).name})")
    stopped = int(line[0].split("step ")[1].split()[0])
    assert 2 <= stopped < 8
    assert _steps(ckpts)[-1] == stopped  # the step it stopped at is saved
    return stopped


def test_sigint_then_sigkill_then_resume_matches_uninterrupted(reference_run, tmp_path):
    """Ctrl-C stops after the current step with a checkpoint there, one line and exit 130;
    a resumed run killed with SIGKILL loses only the steps since its last checkpoint; the
    second resume ends bit-identical to the uninterrupted run, each step logged once."""
    cfg, ref_dir, _ = reference_run
    run = tmp_path / "run"
    ckpts = run / "checkpoints"
    stopped = _signal_after_checkpoint_2(cfg, tmp_path, signal.SIGINT)

    proc = _train_until(["--workdir", str(run), "--resume", "--no-eval"],
                        lambda: any(s > stopped for s in _steps(ckpts)),
                        f"a checkpoint after step {stopped}")
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    assert max(_steps(ckpts)) < 8

    summary = train_and_evaluate(None, run, resume=True, log=lambda s: None)
    assert summary["steps"] == 8
    _, _, resumed, _ = restore_run(run, "latest")
    _, _, reference, _ = restore_run(ref_dir, "latest")
    for a, b in zip(_leaves(resumed), _leaves(reference), strict=True):
        np.testing.assert_array_equal(a, b)
    steps = [r["step"] for r in read_metrics(run / "metrics.jsonl") if "train/loss" in r]
    assert steps == sorted(set(steps))  # each logged step once, across both interruptions


def test_sigterm_stops_after_the_step_with_a_checkpoint(reference_run, tmp_path):
    """SIGTERM (kill, a scheduler's preemption) is a Ctrl-C: the step ends, a checkpoint is
    saved there, one line names the signal and the resume command, and the exit code is
    143 (128 + SIGTERM), not a run lost since its last checkpoint."""
    _signal_after_checkpoint_2(reference_run[0], tmp_path, signal.SIGTERM)


def test_best_checkpoint_survives_a_kill_at_any_instant(tiny_config, tmp_path, monkeypatch):
    """Copies of the run folder taken every few ms while validated checkpoints are written
    stand for a SIGKILL at that instant: in each, the best checkpoint is the one known
    before the save or the new one, and it restores and verifies. Resuming from a copy
    taken in the middle of the last save ends with the uninterrupted run's best."""
    import shutil
    import threading

    from distinajax.runs import checkpoint as ckpt_lib

    cfg = _cfg(tiny_config, max_steps=4, eval_every_steps=2, early_stop_metric="val/loss")
    run = tmp_path / "run"
    snaps: list[tuple[int, Path]] = []  # (step being saved, copy)
    real_save = ckpt_lib.Checkpointer.save

    def save(self, step, *args, **kw):
        if kw.get("metrics") is None:
            return real_save(self, step, *args, **kw)
        done = threading.Event()
        errors: list[BaseException] = []

        def work():
            try:
                real_save(self, step, *args, **kw)
            except BaseException as e:  # noqa: BLE001
                errors.append(e)
            finally:
                done.set()

        t = threading.Thread(target=work)
        t.start()
        while True:
            finished = done.is_set()
            dst = tmp_path / f"snap_{step}_{len(snaps)}"
            # a folder renamed or removed while copying: keep the rest
            with contextlib.suppress(shutil.Error):
                shutil.copytree(run, dst, ignore_dangling_symlinks=True,
                                copy_function=_copy_if_present, dirs_exist_ok=True)
            snaps.append((step, dst))
            if finished:
                break
            time.sleep(0.01)
        t.join()
        if errors:
            raise errors[0]

    monkeypatch.setattr(ckpt_lib.Checkpointer, "save", save)
    train_and_evaluate(cfg, run, log=lambda s: None)
    monkeypatch.setattr(ckpt_lib.Checkpointer, "save", real_save)
    vals = {r["step"]: r["val/loss"] for r in read_metrics(run / "metrics.jsonl")
            if "val/loss" in r}
    assert sorted(vals) == [2, 4] and len(snaps) >= 4

    _, abstract, _ = restore_train_state(run, "best")
    checked = 0
    by_step = {st: [sn for s2, sn in snaps if s2 == st] for st in vals}
    sample = [(st, sns[i]) for st, sns in by_step.items()
              for i in sorted({round(j * (len(sns) - 1) / 4) for j in range(5)})]
    for step, snap in sample:
        known_before = [s for s in vals if s < step]
        ck = ckpt_lib.Checkpointer(snap / "checkpoints", metric="val/loss")
        try:
            best = ck.best()
            if not known_before:
                continue
            assert best is not None, f"best lost in {snap}"
            prev = min(known_before, key=lambda s: vals[s])
            assert best["step"] in (prev, step), (best, prev, step)
            ck.restore(best["step"], abstract)  # restores and matches its digest
            checked += 1
        finally:
            ck.close()
    assert checked >= 2
    mid = [snap for step, snap in snaps if step == 4]
    resumed = mid[len(mid) // 2]
    train_and_evaluate(None, resumed, resume=True, log=lambda s: None)
    _, _, a, step_a = restore_run(resumed, "best")
    _, _, b, step_b = restore_run(run, "best")
    assert step_a == step_b == min(vals, key=lambda s: vals[s])
    for x, y in zip(_leaves(a), _leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)


def _copy_if_present(src, dst):
    import shutil

    with contextlib.suppress(FileNotFoundError):  # removed meanwhile: the kill came after
        shutil.copy2(src, dst)


def test_damaged_checkpoint_bytes_are_detected(reference_run, tmp_path, capsys):
    import shutil

    from distinajax.commands.evaluate import evaluate_main
    from distinajax.runs.checkpoint import CheckpointError

    _, ref_dir, _ = reference_run
    run = tmp_path / "run"
    shutil.copytree(ref_dir, run)
    files = [f for f in (run / "checkpoints" / "8" / "variables").rglob("*") if f.is_file()]
    big = max(files, key=lambda f: f.stat().st_size)
    data = bytearray(big.read_bytes())
    mid = len(data) // 2
    data[mid:mid + 4096] = bytes(b ^ 0xFF for b in data[mid:mid + 4096])
    big.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=r"checkpoints/8"):
        restore_run(run, "latest")
    capsys.readouterr()
    code = evaluate_main(["--workdir", str(run), "--checkpoint", "latest"])
    err = capsys.readouterr().err
    assert code == 1 and "Traceback" not in err
    assert err.count("\n") == 1 and "checkpoints/8" in err and "damaged" in err
