"""The training loop: `train_and_evaluate(config, workdir)`.

One jitted step over a fixed canvas; data parallel over every visible device with a
`jax.make_mesh` mesh (batch split over "data", parameters replicated) and plain `jax.jit`;
validation with the NMS-free distance metrics (and the paper protocol when enabled),
early stopping, orbax checkpoints (latest + best) that resume exactly.
"""

from __future__ import annotations

import json
import shutil
import signal
import threading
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
from distinajax.errors import UsageError, UserError
from distinajax.losses import make_detection_loss
from distinajax.matching import Matcher
from distinajax.optim import make_optimizer
from distinajax.parallel import (
    check_batch_divides,
    make_mesh,
    maybe_initialize_distributed,
    shard_batch,
)
from distinajax.runs.checkpoint import Checkpointer
from distinajax.runs.state import TrainState, create_train_state
from distinajax.training.logs import MetricsLogger, plot_training_curves
from distinajax.training.step import LOSS_TERMS, make_train_step


class NonFiniteLossError(UserError, FloatingPointError):
    """A loss term or the gradient norm went NaN/inf; names the step and the term."""


class RunExistsError(UsageError, RuntimeError):
    """The workdir already holds a run and neither resume nor overwrite was asked for."""


class TrainingInterrupted(KeyboardInterrupt):
    """SIGINT: the loop stopped after a step, saved a checkpoint there and ends cleanly."""

    def __init__(self, step: int, workdir: Path, saved: bool):
        self.step, self.workdir, self.saved = step, workdir, saved
        where = f"checkpoint saved at step {step}" if saved else f"stopped at step {step}"
        super().__init__(f"interrupted: {where} in {workdir}; continue with: "
                         f"python train.py --workdir {workdir} --resume")


# Fields that may differ between a run's config.json and the config given with --resume:
# they change how long or how verbosely the run goes on, not what it trains. Changing the
# length recomputes the learning-rate schedule for the new total (logged).
SAFE_ON_RESUME = (
    "train.epochs", "train.max_steps", "train.patience", "train.progress", "train.log_every",
    "data.workers", "data.worker_buffer", "eval.batch_size",
)


def config_differences(saved: Config, given: Config) -> list[str]:
    """'section.key' of every field that differs (and 'name')."""
    a, b = config_lib.to_dict(saved), config_lib.to_dict(given)
    out = ["name"] if a.get("name") != b.get("name") else []
    for section in config_lib.SECTIONS:
        for key in sorted(set(a[section]) | set(b[section])):
            if a[section].get(key) != b[section].get(key):
                out.append(f"{section}.{key}")
    return out


def run_exists(workdir: Path) -> bool:
    """A train.py run lives here: its config, its metrics or any checkpoint step."""
    ckpt = workdir / "checkpoints"
    return ((workdir / "config.json").exists() or (workdir / "metrics.jsonl").exists()
            or (ckpt.is_dir() and any(p.name.isdigit() for p in ckpt.iterdir())))


def prepare_workdir(workdir: Path, config: Config | None, *, resume: bool, overwrite: bool,
                    log: Callable[[str], None]) -> Config:
    """Guards a run folder and returns the config to train with.

    - a new run never writes into a folder holding another run (RunExistsError), unless
      `overwrite`, which moves the old run aside to `<workdir>.replaced-<time>`;
    - `resume` needs a run (ConfigError otherwise: a mistyped path must not start afresh)
      and trains the run's own config; a given config may differ only in SAFE_ON_RESUME.
    """
    cfg_path = workdir / "config.json"
    if resume:
        if not cfg_path.exists():
            raise ConfigError(f"--resume: {workdir} holds no run (no config.json); check the "
                              "path, or drop --resume to start a new run there")
        saved = config_lib.load(cfg_path)
        if config is None:
            return saved
        diff = config_differences(saved, config)
        unsafe = [k for k in diff if k not in SAFE_ON_RESUME]
        if unsafe:
            raise ConfigError(
                f"--resume: the given config differs from the run's ({cfg_path}) in "
                f"{', '.join(unsafe)}; resume without --config/--set to continue the run as it "
                f"was, or start a new --workdir. Changeable on resume: {', '.join(SAFE_ON_RESUME)}")
        if diff:
            log(f"resuming with changed {', '.join(diff)} (the learning-rate schedule follows "
                "the new length)")
        return config
    if config is None:
        raise ConfigError("no config given for a new run")
    if run_exists(workdir):
        if not overwrite:
            raise RunExistsError(
                f"{workdir} already holds a run; continue it with --resume, train into another "
                "--workdir, or pass --overwrite to move the old run aside (nothing is deleted)")
        aside = workdir.with_name(f"{workdir.name}.replaced-{time.strftime('%Y%m%d-%H%M%S')}")
        n = 1
        while aside.exists():
            aside = aside.with_name(f"{aside.name}-{n}")
            n += 1
        shutil.move(str(workdir), str(aside))
        log(f"--overwrite: moved the previous run to {aside}")
    return config


def _truncate_metrics(path: Path, last_step: int) -> None:
    """After a resume at `last_step`, drop the records of steps that will be trained again
    (and a line cut by a kill), so metrics.jsonl holds each step once."""
    if not path.exists():
        return
    keep = []
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if int(rec.get("step", 0)) <= last_step:
            keep.append(line)
    tmp = path.with_suffix(".jsonl.tmp")
    tmp.write_text("".join(k + "\n" for k in keep))
    tmp.replace(path)


class _SigintFlag:
    """First Ctrl-C asks the loop to stop after the current step (and save); a second one
    interrupts at once. Only in the main thread, where Python delivers signals."""

    def __init__(self, log: Callable[[str], None]):
        self.set, self._log, self._old = False, log, None

    def __enter__(self) -> _SigintFlag:
        if threading.current_thread() is threading.main_thread():
            self._old = signal.signal(signal.SIGINT, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        if self.set:
            raise KeyboardInterrupt
        self.set = True
        self._log("\ninterrupt: stopping after this step and saving a checkpoint "
                  "(Ctrl-C again to stop at once)")

    def __exit__(self, *exc) -> None:
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)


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


def _nonfinite_message(step: int, m: dict[str, float]) -> str:
    bad = [k for k in ("loss", *LOSS_TERMS, "grad_norm") if not np.isfinite(m.get(k, 0.0))]
    return (f"non-finite values at step {step}: {', '.join(bad) or 'unknown'} "
            f"({', '.join(f'{k}={m[k]}' for k in ('cls', 'box', 'distance', 'grad_norm'))}); "
            "the last good checkpoint is kept. Lower the learning rate, or set "
            "train.skip_nonfinite=true to skip such steps.")


def validate(state: TrainState, model, frames, config: Config, loss_fn: Callable,
             steps: tuple | None = None) -> dict[str, Any]:
    """Validation over a whole split: losses, the NMS-free distance metrics (`val/mae`...)
    and the paper protocol (`val/mAP`, `val/protocol_mae`...), from one forward pass."""
    from distinajax.evaluation.runner import evaluate_frames

    check_batch_divides(config.eval.batch_size, "eval.batch_size")
    r = evaluate_frames(config, model, state, frames, timing=False, pinhole=False,
                        loss_fn=loss_fn, steps=steps)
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
) -> dict[str, Any]:
    """Trains `config` in `workdir`; returns the final summary (also in summary.json).

    resume: continue the run in `workdir` (config None: the run's own config). overwrite:
    move a run already in `workdir` aside instead of refusing. distance_loss: overrides
    config.loss.distance_loss with any callable `(pred, target) -> elementwise loss`.
    stop_after_steps: end the process-local loop early (tests simulate an interruption).
    SIGINT stops after the current step with a checkpoint (TrainingInterrupted).
    """
    maybe_initialize_distributed()
    workdir = Path(workdir)
    config = prepare_workdir(workdir, config, resume=resume, overwrite=overwrite, log=log)
    if not resume:
        config = classes_from_data(config)
        config_lib.validate_for_training(config)
    tc = config.train

    # Everything that can fail on the config alone fails here, before data or compile time.
    loss_fn = make_detection_loss(config.loss, distance_loss)
    mesh = make_mesh()
    check_batch_divides(tc.batch_size, "train.batch_size")
    # Collect mode: a bad object is counted, reported and kept as an ignore region when its
    # box is readable; a strict read (`python -m distinajax.data check`) lists every problem.
    workdir.mkdir(parents=True, exist_ok=True)
    splits, info = load_splits(config.data, seed=tc.seed, split_out=workdir,
                               splits=("train", "val"), on_error="collect", log=log)
    for name, summary in info["summaries"].items():
        if not summary.ok:
            log(f"data problems in split {name}:\n{summary.format()}")
    train_frames, val_frames = splits["train"], splits["val"]
    overflow = pipeline.overflow_stats(train_frames, config.data)
    note = overflow.message(config.data)
    if note:
        log(note)
    steps_per_epoch = tc.steps_per_epoch or max(len(train_frames) // tc.batch_size, 1)
    total_steps = tc.max_steps or tc.epochs * steps_per_epoch

    anchors = AnchorGenerator.from_config(config.anchors, config.model.levels)(
        config.data.canvas)
    matcher = Matcher.from_config(config.anchors)
    tx, schedule = make_optimizer(config.optim, total_steps)
    run_seed = tc.seed if tc.init_seed is None else tc.init_seed
    rng = jax.random.key(run_seed)
    t0 = time.time()
    model, state = create_train_state(config, tx, rng)
    if config.model.backbone_weights and not resume:
        # A converted folder, a run folder or a weights file (ImageNet or a detector);
        # what does not fit starts fresh and is reported (docs/interop.md).
        from distinajax.runs.folder import init_variables_from

        variables = init_variables_from(config.model.backbone_weights, config,
                                        state.variables(), log=log)
        state = state.replace(
            params=variables["params"],
            batch_stats=variables.get("batch_stats", state.batch_stats),
            opt_state=tx.init(variables["params"]),
        )
    replicated = NamedSharding(mesh, P())
    state = jax.device_put(state, replicated)
    jax.block_until_ready(state)
    init_time = time.time() - t0
    # config.json marks the folder as a run (prepare_workdir): written once data, model and
    # loss are known to work, so a start that failed on any of them can simply be rerun.
    config_lib.save(config, workdir / "config.json")

    train_step = make_train_step(model, tx, schedule, loss_fn, anchors.boxes, matcher,
                                 skip_nonfinite=tc.skip_nonfinite)

    from distinajax.evaluation.runner import make_evaluation_steps

    eval_steps = make_evaluation_steps(config, model, loss_fn)
    mode = config_lib.metric_mode(tc.early_stop_metric, tc.early_stop_mode)
    ckpt = Checkpointer(workdir / "checkpoints", metric=tc.early_stop_metric,
                        mode=mode, keep_latest=max(tc.max_to_keep, 1) + 1)
    stopper = EarlyStopping(tc.patience, mode)
    dataset = pipeline.build_train_dataset(
        train_frames, config.data, seed=run_seed, batch_size=tc.batch_size // jax.process_count(),
        shard_index=jax.process_index(), shard_count=jax.process_count(),
    )
    iterator = pipeline.make_iterator(dataset, workers=config.data.workers,
                                      buffer=config.data.worker_buffer)
    start_step = 0
    skipped = 0
    if resume:
        restored = ckpt.restore_latest_good(state)
        if restored is None:
            log(f"--resume: no usable checkpoint in {ckpt.directory}; starting from scratch")
        else:
            start_step, state, data_state, meta = restored
            state = jax.device_put(state, replicated)
            iterator.set_state(_decode_state(data_state))
            stopper.load(meta["early_stopping"])
            skipped = meta.get("skipped_steps", 0)
            log(f"resumed from step {start_step} ({ckpt.directory})")
    _truncate_metrics(workdir / "metrics.jsonl", start_step)

    logger = MetricsLogger(workdir)
    log(f"training {config.name}: ResNet-{config.model.depth} {config.model.variant} "
        f"({config.model.distance_head} head), {len(train_frames)} train / {len(val_frames)} val "
        f"frames, {total_steps} steps ({steps_per_epoch}/epoch), batch {tc.batch_size} on "
        f"{jax.device_count()} {jax.devices()[0].platform} device(s); init {init_time:.1f} s")

    bar = None
    if tc.progress:
        from tqdm import tqdm

        bar = tqdm(total=total_steps, initial=start_step, unit="step", dynamic_ncols=True,
                   mininterval=1.0)

    def meta() -> dict:
        return {"step": step, "epoch": step / steps_per_epoch,
                "early_stopping": stopper.state(), "skipped_steps": skipped,
                "config_name": config.name}

    pending: list[dict] = []
    last_val: dict[str, Any] = {}
    stopped_early = False
    step = start_step
    t_log, n_log = time.time(), 0
    compile_time = None

    def flush() -> None:
        nonlocal pending, skipped, t_log, n_log
        if not pending:
            return
        host = _fetch(pending)
        first = step - len(host) + 1
        for i, m in enumerate(host):
            if m["finite"] < 1.0:
                if tc.skip_nonfinite:
                    skipped += 1
                    log(f"skipped step {first + i}: {_nonfinite_message(first + i, m)}")
                else:
                    raise NonFiniteLossError(_nonfinite_message(first + i, m))
        dt = max(time.time() - t_log, 1e-9)
        ips = n_log * tc.batch_size / dt
        mean = {k: float(np.mean([m[k] for m in host])) for k in host[0]}
        logger.write(step, {f"train/{k}": v for k, v in mean.items() if k != "finite"}
                     | {"train/images_per_s": ips}, epoch=step / steps_per_epoch)
        if bar is not None:
            bar.set_postfix(loss=f"{mean['loss']:.3f}", cls=f"{mean['cls']:.3f}",
                            box=f"{mean['box']:.3f}", dist=f"{mean['distance']:.3f}",
                            img_s=f"{ips:.1f}", refresh=False)
        pending, t_log, n_log = [], time.time(), 0

    sigint = _SigintFlag(log)
    try:
        sigint.__enter__()
        while step < total_steps:
            batch = next(iterator)
            tb = time.time()
            state, metrics = train_step(state, shard_batch(batch, mesh))
            if compile_time is None:
                jax.block_until_ready(metrics)
                compile_time = time.time() - tb
                t_log = time.time()
            else:
                n_log += 1
            pending.append(metrics)
            step += 1
            if bar is not None:
                bar.update(1)
            if step % max(tc.log_every, 1) == 0:
                flush()
            at_epoch_end = step % steps_per_epoch == 0
            do_eval = (
                (tc.eval_every_steps > 0 and step % tc.eval_every_steps == 0)
                or (tc.eval_every_steps <= 0 and at_epoch_end
                    and (step // steps_per_epoch) % max(tc.eval_every_epochs, 1) == 0)
                or step == total_steps
            )
            if do_eval:
                flush()
                tv = time.time()
                last_val = validate(state, model, val_frames, config, loss_fn, eval_steps)
                last_val["val/seconds"] = time.time() - tv
                if tc.early_stop_metric not in last_val:
                    raise ConfigError(
                        f"train.early_stop_metric={tc.early_stop_metric!r} is not produced by "
                        f"validation; choose one of {sorted(set(last_val) - {'val/seconds'})}")
                logger.write(step, last_val, epoch=step / steps_per_epoch)
                should_stop = stopper.update(last_val.get(tc.early_stop_metric), step)
                log(_val_line(step, step / steps_per_epoch, last_val, stopper))
                ckpt.save(step, state, _encode_state(iterator.get_state()), meta(),
                          metrics=last_val)
                if should_stop:
                    log(f"early stopping at step {step}: {tc.early_stop_metric} did not improve "
                        f"for {stopper.patience} validations (best {stopper.best} at step "
                        f"{stopper.best_step})")
                    stopped_early = True
                    break
            elif tc.checkpoint_every_steps > 0 and step % tc.checkpoint_every_steps == 0:
                flush()
                ckpt.save(step, state, _encode_state(iterator.get_state()), meta())
            if stop_after_steps is not None and step >= stop_after_steps:
                flush()
                break
            if sigint.set:
                flush()
                if step not in ckpt.steps():  # not already saved at this step just above
                    ckpt.save(step, state, _encode_state(iterator.get_state()), meta())
                raise TrainingInterrupted(step, workdir, True)
        flush()
    finally:
        sigint.__exit__()
        if bar is not None:
            bar.close()
        logger.close()
        ckpt.close()
        if hasattr(iterator, "close"):
            iterator.close()

    plot_training_curves(workdir / "metrics.jsonl", workdir / "training_curves.png")
    summary = {
        "config": config.name,
        "steps": step,
        "total_steps": total_steps,
        "stopped_early": stopped_early,
        "best": stopper.state(),
        "skipped_steps": skipped,
        "init_seconds": init_time,
        "compile_seconds": compile_time,
        "last_validation": last_val,
        "devices": [str(d) for d in jax.devices()],
    }
    tmp = workdir / "summary.json.tmp"
    tmp.write_text(json.dumps(summary, indent=2, default=str) + "\n")
    tmp.replace(workdir / "summary.json")
    return summary


def _val_line(step: int, epoch: float, v: dict, stopper: EarlyStopping) -> str:
    def f(k, fmt=".3f"):
        x = v.get(k)
        return "n/a" if x is None else format(x, fmt)

    extra = f" mAP {f('val/mAP')}" if "val/mAP" in v else ""
    return (f"[val] step {step} epoch {epoch:.2f}: loss {f('val/loss')} (cls {f('val/cls')}, "
            f"box {f('val/box')}, dist {f('val/distance')}){extra} | NMS-free MAE "
            f"{f('val/mae')} m, protocol MAE {f('val/protocol_mae')} m "
            f"({f('val/protocol_tp', '.0f')} TPs), "
            f"RMSE {f('val/rmse')}, MRE {f('val/mre')}, anchor recall "
            f"{f('val/anchor_recall', '.2f')} | best {stopper.best} @ {stopper.best_step}, "
            f"patience {stopper.bad}/{stopper.patience}")


def _encode_state(state: Any) -> Any:
    """grain iterator state -> JSON (bytes become {'__bytes__': latin-1 text})."""
    if isinstance(state, bytes):
        return {"__bytes__": state.decode("latin-1")}
    if isinstance(state, dict):
        return {k: _encode_state(v) for k, v in state.items()}
    if isinstance(state, list | tuple):
        return [_encode_state(v) for v in state]
    return state


def _decode_state(state: Any) -> Any:
    if isinstance(state, dict):
        if set(state) == {"__bytes__"}:
            return state["__bytes__"].encode("latin-1")
        return {k: _decode_state(v) for k, v in state.items()}
    if isinstance(state, list):
        return [_decode_state(v) for v in state]
    return state


