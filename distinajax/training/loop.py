"""The training loop: `train_and_evaluate(config, workdir)`.

One jitted step over a fixed canvas; data parallel over every visible device with a
`jax.make_mesh` mesh (batch split over "data", parameters replicated) and plain `jax.jit`;
validation with the NMS-free distance metrics and the paper protocol, early stopping,
orbax checkpoints (latest + best) that resume exactly.

Read top to bottom: `setup_run` (config, data, model, state, steps: everything that can
fail does so before the first step), `restore_run_state` (a resume), `run_steps` (the loop:
train, log, validate, checkpoint, stop), `write_summary`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import signal
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from distinajax import config as config_lib
from distinajax.anchors import AnchorGenerator
from distinajax.config import Config, ConfigError
from distinajax.data import pipeline
from distinajax.data.datasets import classes_from_data, load_splits
from distinajax.data.focal_sources import require_focals
from distinajax.data.splits import overlap_note
from distinajax.errors import UserError
from distinajax.hardware import bfloat16_note
from distinajax.losses import distance_loss_path, make_detection_loss
from distinajax.matching import Matcher
from distinajax.memory import release_freed_memory
from distinajax.models import conv_tuner
from distinajax.optim import make_optimizer
from distinajax.parallel import (
    any_process,
    check_batch_divides,
    is_main_process,
    main_process_first,
    main_process_value,
    make_mesh,
    maybe_initialize_distributed,
    process_local,
    shard_batch,
    to_process_local,
)
from distinajax.runs.checkpoint import Checkpointer
from distinajax.runs.run_folder import SPLIT_FILES, RunFolder
from distinajax.runs.run_folder import SUMMARY as SUMMARY_NAME
from distinajax.runs.state import TrainState, create_train_state
from distinajax.runtime import RuntimeOptions
from distinajax.training.logs import MetricsLogger, fmt_number, plot_training_curves
from distinajax.training.signals import StopSignals, TrainingInterrupted
from distinajax.training.train_step import LOSS_TERMS, make_train_step
from distinajax.training.workdir import prepare_workdir, truncate_metrics


class NonFiniteLossError(UserError, FloatingPointError):
    """A loss term or the gradient norm went NaN/inf; names the step and the term."""


class EarlyStopping:
    """Patience counted in validations without improvement of `metric`."""

    def __init__(self, patience: int, mode: str = "min"):
        self.patience, self.mode = patience, mode
        self.best: float | None = None
        self.best_step: int | None = None
        self.bad = 0

    def update(self, value: float | None, step: int) -> bool:
        """Records a validation; returns True when training should stop."""
        improved = value is not None and (
            self.best is None
            or (value < self.best if self.mode == "min" else value > self.best)
        )
        if improved:
            self.best, self.best_step, self.bad = float(value), step, 0
        else:
            self.bad += 1
        return self.patience > 0 and self.bad >= self.patience

    def state(self) -> dict:
        return {"best": self.best, "best_step": self.best_step, "bad": self.bad}

    def load(self, s: dict) -> None:
        self.best, self.best_step, self.bad = s["best"], s["best_step"], s["bad"]


def _fetch(metrics_list: list[dict]) -> list[dict[str, float]]:
    host = jax.device_get(metrics_list)
    return [{k: float(v) for k, v in m.items()} for m in host]


def _nonfinite_message(step: int, m: dict[str, float], saved: list[int] | None = None) -> str:
    bad = [k for k in ("loss", *LOSS_TERMS, "grad_norm") if not np.isfinite(m.get(k, 0.0))]
    if saved is None:
        kept = ""
    elif saved:
        kept = f" the last good checkpoint (step {saved[-1]}) is kept."
    else:
        kept = " no checkpoint was saved before it."
    return (f"non-finite values at step {step}: {', '.join(bad) or 'unknown'} "
            f"({', '.join(f'{k}={m[k]}' for k in ('cls', 'box', 'distance', 'grad_norm'))});"
            f"{kept} Lower the learning rate, or set train.skip_nonfinite=true to skip such "
            "steps.")


def validate(state: TrainState, model, frames, config: Config, loss_fn: Callable,
             steps: tuple | None = None) -> dict[str, Any]:
    """Validation over a whole split: losses, the NMS-free distance metrics (`val/mae`...)
    and the paper protocol (`val/mAP`, `val/protocol_mae`...), from one forward pass."""
    from distinajax.evaluation.runner import evaluate_frames

    # Several processes: each validates the whole split on its own devices (no detections
    # cross machines); the numbers agree and process 0's decide (main_process_value).
    with process_local():
        check_batch_divides(config.eval.batch_size, "eval.batch_size")
        r = evaluate_frames(config, model, to_process_local(state.variables()), frames,
                            timing=False, pinhole=False, loss_fn=loss_fn, steps=steps)
    out: dict[str, Any] = {f"val/{k}": v for k, v in r["losses"].items()}
    for k, v in (r["nms_free"] or {}).items():
        out[f"val/{k.lower()}" if k in ("MAE", "RMSE", "MRE", "RMSLE") else f"val/{k}"] = v
    out["val/mAP"] = r["mAP"]
    pooled = r["distance"]["pooled"]
    for k in ("MAE", "RMSE", "MRE", "RMSLE"):
        out[f"val/protocol_{k.lower()}"] = pooled.get(k)
    out["val/protocol_tp"] = r.get("num_tp", pooled.get("count"))
    return out


def train_and_evaluate(
    config: Config | None,
    workdir: str | Path,
    *,
    resume: bool = False,
    overwrite: bool = False,
    distance_loss: str | Callable | None = None,
    log: Callable[[str], None] = print,
    stop_after_steps: int | None = None,
    runtime: RuntimeOptions | None = None,
) -> dict[str, Any]:
    """Trains `config` in `workdir`; returns the final summary (also in summary.json).

    resume: continue the run in `workdir` (config None: the run's own config). overwrite:
    move a run already in `workdir` aside instead of refusing. distance_loss: overrides
    config.loss.distance_loss with any callable `(pred, target) -> elementwise loss`.
    stop_after_steps: end the process-local loop early (tests simulate an interruption).
    runtime: how the steps compile (default: the environment's, `RuntimeOptions.from_env`).
    SIGINT or SIGTERM stops after the current step with a checkpoint (TrainingInterrupted).
    """
    maybe_initialize_distributed()  # before process_index() below touches a device
    folder = RunFolder(workdir)
    # One process trains a folder at a time: the second command ends here, naming the
    # holder, before it reads or writes anything (several processes of one run: process 0
    # holds it for all).
    lock = folder.lock(log) if is_main_process() else contextlib.nullcontext()
    with lock:
        run = setup_run(config, workdir, resume=resume, overwrite=overwrite,
                        distance_loss=distance_loss, log=log, runtime=runtime)
        try:
            start_step = restore_run_state(run) if resume else 0
            finished = _finished_summary(run, start_step) if resume else None
            if finished is not None:
                return finished
            if run.main:
                truncate_metrics(folder.metrics, start_step)
            run.log(run.describe())
            result = run_steps(run, start_step, stop_after_steps=stop_after_steps)
        finally:
            run.close()
        return write_summary(run, result)


def _finished_summary(run: Run, start_step: int) -> dict[str, Any] | None:
    """A resumed run with nothing left to train (all its steps done, or stopped early with
    the same patience): its summary.json, unchanged, marked `already_finished`; None when
    there is training to do."""
    s = run.stopper
    done = start_step >= run.total_steps
    stopped = s.patience > 0 and s.bad >= s.patience
    if not (done or stopped):
        return None
    why = (f"all {run.total_steps} steps done" if done else
           f"stopped early at step {start_step} (patience {s.patience})")
    run.log(f"--resume: {run.workdir} already finished ({why}); nothing to train and nothing "
            "changed. To train on, raise train.max_steps / train.epochs (or train.patience) "
            f"with --resume --set; to evaluate: python evaluate.py --workdir {run.workdir}")
    summary = RunFolder(run.workdir).read_summary()
    if summary is None:  # killed between the last checkpoint and the summary: write it now
        summary = write_summary(run, LoopResult(start_step, stopped, {}, None))
    return {**summary, "already_finished": True}


@dataclasses.dataclass
class Run:
    """Everything a training run holds between setup and summary."""

    config: Config
    workdir: Path
    log: Callable[[str], None]
    main: bool  # process 0: logs and writes the run's files; every process trains
    model: Any
    state: TrainState
    mesh: Any
    loss_fn: Callable
    train_step: Callable
    eval_steps: tuple
    train_frames: list
    val_frames: list
    ckpt: Checkpointer
    stopper: EarlyStopping
    iterator: Any
    steps_per_epoch: int
    total_steps: int
    init_seconds: float
    tx: Any = None  # the optimiser: a resume that finds no checkpoint re-initialises with it
    run_seed: int = 16
    skipped: int = 0
    split_note: str | None = None  # the train split shares frames with val (allowed)

    def describe(self) -> str:
        c, tc = self.config, self.config.train
        return (f"training {c.name}: ResNet-{c.model.depth} {c.model.variant} "
                f"({c.model.distance_head} head), {len(self.train_frames)} train / "
                f"{len(self.val_frames)} val frames, {self.total_steps} steps "
                f"({self.steps_per_epoch}/epoch), batch {tc.batch_size} on "
                f"{jax.device_count()} {jax.devices()[0].platform} device(s); "
                f"init {self.init_seconds:.1f} s")

    def meta(self, step: int) -> dict:
        """The bookkeeping saved with each checkpoint."""
        return {"step": step, "epoch": step / self.steps_per_epoch,
                "early_stopping": self.stopper.state(), "skipped_steps": self.skipped,
                "config_name": self.config.name}

    def save(self, step: int, metrics: dict | None = None) -> None:
        self.ckpt.save(step, self.state, self.meta(step), iterator=self.iterator,
                       metrics=metrics)

    def close(self) -> None:
        self.ckpt.close()
        if hasattr(self.iterator, "close"):
            self.iterator.close()


def setup_run(config: Config | None, workdir: str | Path, *, resume: bool, overwrite: bool,
              distance_loss: str | Callable | None, log: Callable[[str], None],
              runtime: RuntimeOptions | None = None) -> Run:
    """Config, data, model, initial state, jitted steps, checkpointer and data iterator.
    Everything that can fail on the config alone fails first, before data or compile time;
    config.json is written once data, model and loss have loaded. A new run that fails
    before that leaves nothing a rerun would obey: the split files it wrote into the
    folder are removed (a corrected rerun with another data.split_dir uses that one)."""
    folder = RunFolder(workdir)
    fresh = not resume and not folder.config.exists()
    before = {n for n in SPLIT_FILES if (folder.path / n).exists()}
    try:
        return _setup_run(config, workdir, resume=resume, overwrite=overwrite,
                          distance_loss=distance_loss, log=log,
                          runtime=runtime or RuntimeOptions.from_env())
    except BaseException:
        if fresh and is_main_process() and not folder.config.exists():
            for name in SPLIT_FILES:
                if name not in before:
                    (folder.path / name).unlink(missing_ok=True)
        raise


def _setup_run(config: Config | None, workdir: str | Path, *, resume: bool, overwrite: bool,
               distance_loss: str | Callable | None, log: Callable[[str], None],
               runtime: RuntimeOptions) -> Run:
    maybe_initialize_distributed()
    main = is_main_process()
    if not main:
        log = _silent
    workdir = Path(workdir)
    with main_process_first("prepare_workdir"):
        config = prepare_workdir(workdir, config, resume=resume, overwrite=overwrite, log=log)
    if not resume:
        config = classes_from_data(config)
        config_lib.validate_for_training(config)
        if distance_loss is not None:  # config.json records it: --resume rebuilds the loss
            config = config_lib.replace(
                config, loss={"distance_loss": distance_loss_path(distance_loss)})
    tc = config.train
    # this run's tuning budget and choices; on resume, the forms the run trained with
    conv_tuner.TUNER.start_run(
        workdir if resume and config.model.conv_impl == "auto" else None)
    loss_fn = make_detection_loss(config.loss, distance_loss,
                                  uncertainty=config.model.distance_uncertainty)
    mesh = make_mesh()
    check_batch_divides(tc.batch_size, "train.batch_size")

    # Collect mode: a bad object is counted, reported and kept as an ignore region when its
    # box is readable; a strict read (`python -m distinajax.data check`) lists every problem.
    workdir.mkdir(parents=True, exist_ok=True)
    with main_process_first("load_splits"):  # generated data and split files: made once
        splits, info = load_splits(config.data, seed=tc.seed, split_out=workdir,
                                   splits=("train", "val"), on_error="collect", log=log,
                                   run_split_first=resume)
    for name, summary in info["summaries"].items():
        if not summary.ok:
            log(f"data problems in split {name}:\n{summary.format()}")
    split_note = overlap_note(info)
    if split_note:
        log(split_note)
    # a camera-aware model needs a focal length per frame: refused here, before compiling
    train_frames = require_focals(splits["train"], config, log)
    val_frames = require_focals(splits["val"], config, log)
    note = pipeline.overflow_stats(train_frames, config.data).message(config.data)
    if note:
        log(note)
    bf16 = bfloat16_note(config.model.dtype, jax.default_backend())
    if bf16:
        log(bf16)
    steps_per_epoch = tc.steps_per_epoch or max(len(train_frames) // tc.batch_size, 1)
    total_steps = tc.max_steps or tc.epochs * steps_per_epoch

    t0 = time.time()
    tx, schedule = make_optimizer(config.optim, total_steps)
    run_seed = tc.seed if tc.init_seed is None else tc.init_seed
    model, state = _initial_state(config, tx, run_seed, from_weights=not resume, log=log)
    state = jax.device_put(state, NamedSharding(mesh, P()))
    jax.block_until_ready(state)
    init_seconds = time.time() - t0
    # config.json marks the folder as a run (prepare_workdir): written once data, model and
    # loss are known to work, so a start that failed on any of them can simply be rerun.
    if main:
        config_lib.save(config, RunFolder(workdir).config)

    anchors = AnchorGenerator.from_config(config.anchors, config.model.levels)(
        config.data.canvas)
    from distinajax.evaluation.runner import make_evaluation_steps
    from distinajax.inference.program import camera_to_metres

    train_step = make_train_step(model, tx, schedule, loss_fn, anchors.boxes,
                                 Matcher.from_config(config.anchors),
                                 skip_nonfinite=tc.skip_nonfinite,
                                 to_metres=camera_to_metres(config),
                                 xla_scheduler=runtime.xla_scheduler,
                                 xla_ynnpack=runtime.xla_ynnpack)
    mode = config_lib.metric_mode(tc.early_stop_metric, tc.early_stop_mode)
    dataset = pipeline.build_train_dataset(
        train_frames, config.data, seed=run_seed, batch_size=tc.batch_size // jax.process_count(),
        shard_index=jax.process_index(), shard_count=jax.process_count(),
    )
    return Run(
        config=config, workdir=workdir, log=log, main=main, model=model, state=state,
        mesh=mesh, loss_fn=loss_fn, train_step=train_step,
        eval_steps=make_evaluation_steps(config, model, loss_fn, runtime),
        train_frames=train_frames, val_frames=val_frames,
        ckpt=Checkpointer(RunFolder(workdir).checkpoints, metric=tc.early_stop_metric, mode=mode,
                          keep_latest=max(tc.max_to_keep, 1) + 1),
        stopper=EarlyStopping(tc.patience, mode),
        iterator=pipeline.make_iterator(dataset, workers=config.data.workers,
                                        buffer=config.data.worker_buffer),
        steps_per_epoch=steps_per_epoch, total_steps=total_steps, init_seconds=init_seconds,
        tx=tx, run_seed=run_seed, split_note=split_note,
    )  # fmt: skip


def _initial_state(config: Config, tx, seed: int, *, from_weights: bool,
                   log: Callable[[str], None]) -> tuple[Any, TrainState]:
    """The model and its initial state: random from `seed`, then (a new run with
    model.backbone_weights) whatever fits from a converted folder, a run folder or a
    weights file (ImageNet or a detector); what does not fit starts fresh and is reported
    (docs/interop.md)."""
    model, state = create_train_state(config, tx, jax.random.key(seed))
    if not (config.model.backbone_weights and from_weights):
        return model, state
    from distinajax.runs.folder import init_variables_from

    variables = init_variables_from(config.model.backbone_weights, config, state.variables(),
                                    log=log)
    return model, state.replace(
        params=variables["params"],
        batch_stats=variables.get("batch_stats", state.batch_stats),
        opt_state=tx.init(variables["params"]),
    )


def restore_run_state(run: Run) -> int:
    """A resume: the newest checkpoint that verifies (damaged ones are moved aside) -> the
    step to go on from; the state, data position and early stopping are put back in `run`."""
    restored = run.ckpt.restore_latest_good(run.state, iterator=run.iterator)
    if restored is None:
        # A run killed before its first checkpoint: start it as a new run would, with its
        # pretrained backbone (setup skipped loading it, expecting a checkpoint).
        run.log(f"--resume: no usable checkpoint in {run.ckpt.directory}; starting from "
                "scratch, as a new run of this config")
        try:
            config_lib.validate_for_training(run.config)
        except config_lib.ConfigError as e:
            raise config_lib.ConfigError(
                f"{e} (--resume found no checkpoint to continue from, so the run would "
                "start from scratch)") from None
        if run.config.model.backbone_weights:
            _, state = _initial_state(run.config, run.tx, run.run_seed, from_weights=True,
                                      log=run.log)
            run.state = jax.device_put(state, NamedSharding(run.mesh, P()))
        return 0
    step, state, meta = restored  # the iterator is at the saved position
    run.state = jax.device_put(state, NamedSharding(run.mesh, P()))
    run.stopper.load(meta["early_stopping"])
    run.skipped = meta.get("skipped_steps", 0)
    run.log(f"resumed from step {step} ({run.ckpt.directory})")
    return step


@dataclasses.dataclass
class LoopResult:
    step: int
    stopped_early: bool
    last_validation: dict
    compile_seconds: float | None


class _TrainLog:
    """Step metrics stay on the device until a flush (one transfer per `log_every` steps);
    a flush checks them for non-finite values, then writes their mean."""

    def __init__(self, run: Run, start_step: int):
        self.run = run
        self.pending: list[dict] = []
        self.logger = MetricsLogger(run.workdir) if run.main else _NoLogger()
        self.bar = None
        if run.config.train.progress and run.main:
            from tqdm import tqdm

            self.bar = tqdm(total=run.total_steps, initial=start_step, unit="step",
                            dynamic_ncols=True, mininterval=1.0)
        self.t_log, self.n_timed = time.time(), 0

    def add(self, metrics: dict, timed: bool) -> None:
        self.pending.append(metrics)
        self.n_timed += int(timed)
        if self.bar is not None:
            self.bar.update(1)

    def flush(self, step: int) -> None:
        if not self.pending:
            return
        run, tc = self.run, self.run.config.train
        host = _fetch(self.pending)
        first = step - len(host) + 1
        for i, m in enumerate(host):
            if m["finite"] < 1.0:
                if not tc.skip_nonfinite:
                    raise NonFiniteLossError(
                        _nonfinite_message(first + i, m, run.ckpt.steps()))
                run.skipped += 1
                run.log(f"skipped step {first + i}: {_nonfinite_message(first + i, m)}")
        ips = self.n_timed * tc.batch_size / max(time.time() - self.t_log, 1e-9)
        mean = {k: float(np.mean([m[k] for m in host])) for k in host[0]}
        self.logger.write(step, {f"train/{k}": v for k, v in mean.items() if k != "finite"}
                          | {"train/images_per_s": ips}, epoch=step / run.steps_per_epoch)
        if self.bar is not None:
            self.bar.set_postfix(loss=f"{mean['loss']:.3f}", cls=f"{mean['cls']:.3f}",
                                 box=f"{mean['box']:.3f}", dist=f"{mean['distance']:.3f}",
                                 img_s=f"{ips:.1f}", refresh=False)
        self.pending, self.t_log, self.n_timed = [], time.time(), 0

    def restart_clock(self) -> None:
        """After the first step (its compile is not training speed)."""
        self.t_log, self.n_timed = time.time(), 0

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        self.logger.close()


def _is_validation_step(step: int, run: Run) -> bool:
    tc = run.config.train
    if step == run.total_steps:
        return True
    if tc.eval_every_steps > 0:
        return step % tc.eval_every_steps == 0
    epoch_end = step % run.steps_per_epoch == 0
    return epoch_end and (step // run.steps_per_epoch) % max(tc.eval_every_epochs, 1) == 0


def run_steps(run: Run, start_step: int, *, stop_after_steps: int | None = None
              ) -> LoopResult:
    """Trains from `start_step` to the end, early stopping or an interruption: validates
    and checkpoints on schedule; Ctrl-C or SIGTERM stops after the current step with a
    checkpoint there (TrainingInterrupted)."""
    tc = run.config.train
    tlog = _TrainLog(run, start_step)
    step, last_val, stopped_early, compile_seconds = start_step, {}, False, None
    sigint = StopSignals(run.log)
    try:
        sigint.__enter__()
        while step < run.total_steps:
            batch = next(run.iterator)
            tb = time.time()
            run.state, metrics = run.train_step(run.state, shard_batch(batch, run.mesh))
            if compile_seconds is None:
                jax.block_until_ready(metrics)
                compile_seconds = time.time() - tb
                release_freed_memory()  # the compile's heap, held for the run otherwise
                tlog.restart_clock()
                _record_conv_plans(run, announce=True)
            tlog.add(metrics, timed=step > start_step)
            step += 1
            if step % max(tc.log_every, 1) == 0:
                tlog.flush(step)
            if _is_validation_step(step, run):
                tlog.flush(step)
                last_val = _validate_and_save(run, step, tlog)
                release_freed_memory()  # the first validation compiles its step
                _record_conv_plans(run)  # validation's shapes too
                should_stop = main_process_value(
                    run.stopper.update(last_val.get(tc.early_stop_metric), step))
                run.log(_val_line(step, step / run.steps_per_epoch, last_val, run.stopper))
                run.save(step, metrics=last_val)
                if should_stop:
                    s = run.stopper
                    run.log(f"early stopping at step {step}: {tc.early_stop_metric} did not "
                            f"improve for {s.patience} validations (best "
                            f"{fmt_number(s.best)} at step {s.best_step})")
                    stopped_early = True
                    break
            elif tc.checkpoint_every_steps > 0 and step % tc.checkpoint_every_steps == 0:
                tlog.flush(step)
                run.save(step)
            if stop_after_steps is not None and step >= stop_after_steps:
                break
            if any_process(sigint.set):  # a signal that reached one process stops all
                tlog.flush(step)
                if step not in run.ckpt.steps():  # not already saved at this step just above
                    run.save(step)
                raise TrainingInterrupted(step, run.workdir, True,
                                          sigint.signum or signal.SIGINT)
        tlog.flush(step)
    finally:
        sigint.__exit__()
        tlog.close()
    return LoopResult(step, stopped_early, last_val, compile_seconds)


def _record_conv_plans(run: Run, announce: bool = False) -> None:
    """conv_impl=auto: RUN/conv_plans.json, the forms resume/evaluate/export compile."""
    if run.config.model.conv_impl == "auto" and run.main and \
            conv_tuner.TUNER.record(run.workdir) is not None and announce:
        run.log(conv_tuner.TUNER.summary())


def _validate_and_save(run: Run, step: int, tlog: _TrainLog) -> dict[str, Any]:
    tc = run.config.train
    tv = time.time()
    val = validate(run.state, run.model, run.val_frames, run.config, run.loss_fn, run.eval_steps)
    val["val/seconds"] = time.time() - tv
    if tc.early_stop_metric not in val:
        raise ConfigError(
            f"train.early_stop_metric={tc.early_stop_metric!r} is not produced by "
            f"validation; choose one of {sorted(set(val) - {'val/seconds'})}")
    tlog.logger.write(step, val, epoch=step / run.steps_per_epoch)
    return val


def write_summary(run: Run, result: LoopResult) -> dict[str, Any]:
    """summary.json (atomically) and the training curves; -> the summary."""
    summary = {
        "config": run.config.name, "steps": result.step,
        "total_steps": run.total_steps, "stopped_early": result.stopped_early,
        "best": run.stopper.state(), "skipped_steps": run.skipped,
        "init_seconds": run.init_seconds, "compile_seconds": result.compile_seconds,
        "last_validation": result.last_validation,
        "devices": [str(d) for d in jax.devices()],
    }
    if run.split_note:
        summary["split_overlap"] = run.split_note
    if run.main:
        folder = RunFolder(run.workdir)
        plot_training_curves(folder.metrics, run.workdir / "training_curves.png")
        folder.write_json(SUMMARY_NAME, summary)
    return summary


def _silent(message: str) -> None:
    """The log of processes other than 0 (process 0 tells the run's story once)."""


class _NoLogger:
    """MetricsLogger's stand-in on processes other than 0: metrics are written once."""

    def write(self, step: int, values: dict[str, Any], **extra: Any) -> None:
        pass

    def close(self) -> None:
        pass


def _val_line(step: int, epoch: float, v: dict, stopper: EarlyStopping) -> str:
    def f(k, fmt=".3f"):
        return fmt_number(v.get(k), fmt)

    extra = f" mAP {f('val/mAP')}" if "val/mAP" in v else ""
    return (f"[val] step {step} epoch {epoch:.2f}: loss {f('val/loss')} (cls {f('val/cls')}, "
            f"box {f('val/box')}, dist {f('val/distance')}){extra} | NMS-free MAE "
            f"{f('val/mae')} m, protocol MAE {f('val/protocol_mae')} m "
            f"({f('val/protocol_tp', '.0f')} TPs), "
            f"RMSE {f('val/rmse')}, MRE {f('val/mre')}, anchor recall "
            f"{f('val/anchor_recall', '.2f')} | best {fmt_number(stopper.best)} @ "
            f"{stopper.best_step}, patience {stopper.bad}/{stopper.patience}")


