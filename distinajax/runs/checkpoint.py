"""Orbax checkpoints: model variables, optimiser state, data-iterator state and loop
bookkeeping, latest + best.

Each step folder holds four items: `variables` (params and batch_stats: all that inference
reads), `train` (step counter and optimiser state: only a resumed training reads it),
`data` (the grain iterator's state, one file per process, written by grain's own orbax
handler) and `meta` (bookkeeping and digests). Inference restores `variables` alone, so it
never builds an optimiser or reads Adam's moments.

The best checkpoint is orbax's own record: each validated step stores its metrics inside
the step folder, which orbax finalises atomically with the state, and the best step is
recomputed from those metrics (`best_fn`). There is no second "best" file that a kill
between two writes could leave pointing at nothing.

`max_to_keep` with `best_fn` alone can delete the newest checkpoint when it is not among
the best; a preservation policy that is the union of LatestN and BestN keeps both.

Every checkpoint's meta carries a SHA-256 digest of each restored item's bytes, computed
before the write and verified after each restore: damaged bytes that still decode (a
flipped block of a float array loads as NaNs or noise) are detected, not trained or
evaluated on.

Checkpoints of the earlier layout (one `state` item holding the whole TrainState) still
restore, for inference and for resuming.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import logging
import shutil
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import grain.checkpoint
import jax
import numpy as np
import orbax.checkpoint as ocp
from orbax.checkpoint.checkpoint_managers import preservation_policy as pp

from distinajax.config import metric_mode
from distinajax.errors import UserError
from distinajax.runs.state import TrainState

log = logging.getLogger(__name__)

# meta keys of the digests; LEGACY_DIGEST_KEY is the earlier layout's (one `state` item).
DIGEST_KEYS = {"variables": "variables_sha256", "train": "train_sha256"}
LEGACY_DIGEST_KEY = "state_sha256"
ITEMS = ("variables", "train", "data", "meta")
STEP_KEY = "_step"  # stored beside the metric: orbax's best-N policy breaks ties with it


class CheckpointError(UserError, RuntimeError):
    """A checkpoint is missing, damaged or unreadable; the message names it and what to do."""


def state_digest(state: Any) -> str:
    """SHA-256 over every leaf's path, dtype, shape and bytes (host copies)."""
    h = hashlib.sha256()
    leaves = jax.tree_util.tree_leaves_with_path(jax.device_get(state))
    for path, leaf in leaves:
        arr = np.ascontiguousarray(np.asarray(leaf))
        h.update(f"{jax.tree_util.keystr(path)}|{arr.dtype.str}|{arr.shape}".encode())
        h.update(arr.tobytes())
    return h.hexdigest()


class Checkpointer:
    """Saves {state, data, meta} (+ orbax metrics) under `directory/<step>`."""

    def __init__(self, directory: str | Path, *, metric: str, mode: str = "auto",
                 keep_latest: int = 2, async_save: bool = False):
        self.directory = Path(directory).absolute()
        self.metric, self.mode = metric, metric_mode(metric, mode)
        sign = -1.0 if self.mode == "min" else 1.0
        policy = pp.AnyPreservationPolicy([
            pp.LatestN(n=max(keep_latest, 1)),
            pp.BestN(
                # ties keep the earliest step (orbax keeps the last of its ascending sort),
                # as best() and EarlyStopping name it: the best step named is one on disk
                get_metric_fn=lambda m: (sign * float(m[metric]), -float(m.get(STEP_KEY, 0))),
                n=1,
                keep_checkpoints_without_metrics=False,
            ),
        ])
        options = ocp.CheckpointManagerOptions(
            preservation_policy=policy,
            # best_fn makes orbax track the best step from the metrics it stores with each
            # checkpoint (best_step()); the policy above decides what is kept.
            best_fn=lambda m: float(m[metric]) if m.get(metric) is not None else None,
            best_mode=self.mode,
            enable_async_checkpointing=async_save,
            create=True,
        )
        _drop_untracked_metric_warning()
        # "state": the earlier layout's one item, read only
        self.manager = ocp.CheckpointManager(
            self.directory, options=options, item_names=(*ITEMS, "state"))

    def save(self, step: int, state: TrainState, meta: dict, *, iterator: Any = None,
             metrics: dict | None = None) -> None:
        """Writes step `step`: the state's variables and optimiser state, the data iterator's
        position (when given: a grain iterator, saved by grain's orbax handler, one file per
        process) and `meta`, plus `metrics` for the best-checkpoint record."""
        items = split_state(state)
        meta = {**meta, **{DIGEST_KEYS[k]: state_digest(v) for k, v in items.items()}}
        args = {k: ocp.args.StandardSave(v) for k, v in items.items()}
        args["meta"] = ocp.args.JsonSave(meta)
        if iterator is not None:
            args["data"] = grain.checkpoint.CheckpointSave(iterator)
        clean = None
        if metrics is not None and metrics.get(self.metric) is not None:
            clean = {self.metric: float(metrics[self.metric]), STEP_KEY: int(step)}
        try:
            with _QuietDiskFull():
                self.manager.save(step, args=ocp.args.Composite(**args), metrics=clean,
                                  force=True)
                self.manager.wait_until_finished()
        except Exception as e:  # noqa: BLE001 - orbax and tensorstore raise many types
            if not _is_disk_full(e):
                raise
            self._remove_partial(step)
            kept = [s for s in self.steps() if s != step]
            resume = (f"the run can go on from step {kept[-1]} with --resume" if kept
                      else "no checkpoint was saved before it")
            raise CheckpointError(
                f"no space left on device while saving checkpoint step {step} to "
                f"{self.directory}: free space or choose another --workdir; the partial "
                f"step was removed, and {resume}") from None

    def _remove_partial(self, step: int) -> None:
        """Removes what a failed save of `step` left (orbax's temporary folder), so that
        nothing half-written is where a resume looks."""
        for p in self.directory.glob(f"{step}.orbax-checkpoint-tmp*"):
            shutil.rmtree(p, ignore_errors=True)
        with contextlib.suppress(Exception):
            self.manager.reload()

    def best(self) -> dict | None:
        """{'step', 'metric', 'value'} of the best validated checkpoint on disk, or None."""
        self.manager.reload()
        scored = []
        for step in self.manager.all_steps():
            m = self.manager.metrics(step) or {}
            if m.get(self.metric) is not None:
                scored.append((float(m[self.metric]), step))
        if not scored:
            return None
        # ties keep the earliest step, like EarlyStopping (which needs a strict improvement)
        if self.mode == "min":
            value, step = min(scored)
        else:
            value, step = max(scored, key=lambda vs: (vs[0], -vs[1]))
        return {"step": int(step), "metric": self.metric, "value": value}

    def steps(self) -> list[int]:
        self.manager.reload()
        return sorted(self.manager.all_steps())

    def resolve(self, which: str | int) -> int:
        """'latest', 'best' or a step number -> an existing step."""
        steps = self.steps()
        if not steps:
            raise CheckpointError(f"no checkpoint in {self.directory}: the run saved none yet")
        if which == "latest":
            return steps[-1]
        if which == "best":
            best = self.best()
            if best is None:
                raise CheckpointError(
                    f"no validated checkpoint in {self.directory} (steps: {steps}); use "
                    "--checkpoint latest or a step number")
            return best["step"]
        try:
            step = int(which)
        except (TypeError, ValueError):
            raise CheckpointError(f"unknown checkpoint {which!r}: use best, latest or a step "
                                  f"number ({steps})") from None
        if step not in steps:
            raise CheckpointError(f"checkpoint step {step} not in {self.directory}: {steps}")
        return step

    def restore(self, step: int, abstract_state: TrainState, *,
                iterator: Any = None) -> tuple[TrainState, dict]:
        """-> (state, meta) for resuming training; `iterator` (a fresh grain iterator) is
        moved to the saved position in place. CheckpointError when the step is damaged."""
        if self._is_legacy(step):
            return self._restore_legacy(step, abstract_state, iterator)
        abstract = split_state(abstract_state)
        args = {k: ocp.args.StandardRestore(_shapes(v)) for k, v in abstract.items()}
        args["meta"] = ocp.args.JsonRestore()
        if iterator is not None and not _restore_other_process_count(
                self.directory / str(step), iterator):
            args["data"] = grain.checkpoint.CheckpointRestore(iterator)
        out = self._read(step, args)
        meta = out["meta"] or {}
        for key in abstract:
            self._verify(step, key, out[key], meta.get(DIGEST_KEYS[key]))
        return join_state(out["variables"], out["train"]), meta

    def restore_variables(self, step: int, abstract_variables: dict) -> tuple[dict, dict]:
        """-> ({'params', 'batch_stats'}, meta) for inference: the optimiser state and the
        data position are not read. CheckpointError when the step is damaged."""
        variables = {"params": abstract_variables["params"],
                     "batch_stats": abstract_variables.get("batch_stats", {})}
        if self._is_legacy(step):
            return self._restore_legacy_variables(step, variables)
        out = self._read(step, {"variables": ocp.args.StandardRestore(_shapes(variables)),
                                "meta": ocp.args.JsonRestore()})
        meta = out["meta"] or {}
        self._verify(step, "variables", out["variables"], meta.get(DIGEST_KEYS["variables"]))
        return out["variables"], meta

    def restore_latest_good(self, abstract_state: TrainState, *, iterator: Any = None
                            ) -> tuple[int, TrainState, dict] | None:
        """Newest checkpoint that restores and verifies; a damaged one is reported, moved
        aside (kept for inspection) and the previous one tried."""
        for step in reversed(self.steps()):
            try:
                state, meta = self.restore(step, abstract_state, iterator=iterator)
                return step, state, meta
            except CheckpointError as e:
                aside = self._move_aside(step)
                print(f"WARNING: checkpoint step {step} is corrupt or partial ({e}); moved to "
                      f"{aside}; using the previous one")
        return None

    def _read(self, step: int, args: dict) -> dict:
        try:
            return self.manager.restore(step, args=ocp.args.Composite(**args))
        except Exception as e:  # noqa: BLE001 - the storage layers raise many types
            first = str(e).strip().splitlines()[0][:300] if str(e).strip() else ""
            raise CheckpointError(
                f"checkpoint {self.directory / str(step)} cannot be read "
                f"({type(e).__name__}: {first}); it is damaged or incomplete: use another "
                "step (--checkpoint latest|best|STEP)") from e

    def _verify(self, step: int, item: str, value: Any, expected: str | None) -> None:
        where = self.directory / str(step)
        if expected is None:
            log.warning("checkpoint %s has no digest for %s (written by an older version); "
                        "not verified", where, item)
        elif state_digest(value) != expected:
            raise CheckpointError(
                f"checkpoint {where} is damaged: its {item} do not match the SHA-256 "
                "written with them; use another step (--checkpoint latest|best|STEP)")

    def _is_legacy(self, step: int) -> bool:
        return (self.directory / str(step) / "state").is_dir()

    def _restore_legacy(self, step: int, abstract_state: TrainState, iterator: Any
                        ) -> tuple[TrainState, dict]:
        """The earlier layout: one `state` item (the whole TrainState) and the iterator
        state as JSON with bytes as {'__bytes__': latin-1 text}."""
        out = self._read(step, {"state": ocp.args.StandardRestore(_shapes(abstract_state)),
                                "data": ocp.args.JsonRestore(), "meta": ocp.args.JsonRestore()})
        meta = out["meta"] or {}
        self._verify(step, "state", out["state"], meta.get(LEGACY_DIGEST_KEY))
        if iterator is not None and out["data"]:
            iterator.set_state(_legacy_decode(out["data"]))
        return out["state"], meta

    def _restore_legacy_variables(self, step: int, variables: dict) -> tuple[dict, dict]:
        # The legacy item is one tree: its optimiser state has to be read too, shaped by
        # whatever optimiser wrote it, so it is restored without a target (as saved).
        out = self._read(step, {"state": ocp.args.StandardRestore(),
                                "meta": ocp.args.JsonRestore()})
        meta, saved = out["meta"] or {}, out["state"]
        return {"params": saved["params"], "batch_stats": saved.get("batch_stats") or {}}, meta

    def _move_aside(self, step: int) -> Path:
        """Moves a bad step out of the manager's folder (kept for inspection, never reused),
        so the run can write that step again."""
        src = self.directory / str(step)
        dst = self.directory.parent / "corrupt_checkpoints" / f"{step}_{int(time.time())}"
        dst.parent.mkdir(parents=True, exist_ok=True)
        if src.exists():
            shutil.move(str(src), str(dst))
        self.manager.reload()
        return dst

    def close(self) -> None:
        self.manager.close()


_UNTRACKED_METRIC = "Requested `tracked_metric`; did not provide metrics."


def _untracked_metric_filter(record: logging.LogRecord) -> bool:
    return record.getMessage() != _UNTRACKED_METRIC


def _drop_untracked_metric_warning() -> None:
    """orbax warns on every save without metrics once a best metric is tracked; steps saved
    between validations have none by design (the preservation policy keeps the latest),
    so the warning would be noise on each of them."""
    absl_log = logging.getLogger("absl")
    if _untracked_metric_filter not in absl_log.filters:
        absl_log.addFilter(_untracked_metric_filter)


_DISK_FULL_TEXTS = ("No space left on device", "Disk quota exceeded")
# orbax logs through absl; a failed write's task, never awaited, is logged by asyncio at exit
_NOISY_LOGGERS = ("absl", "asyncio")


class _QuietDiskFull:
    """While a save runs: orbax's and tensorstore's threads report a full disk in dozens of
    logged tracebacks (absl ERROR records with the exception, asyncio's "Task exception was
    never retrieved" at exit, 'Event loop is closed' from callbacks that outlive their loop,
    "coroutine ... was never awaited" warnings at exit). Those are dropped, since the save
    raises one CheckpointError naming the path; every other record and exception passes.
    After a save that failed on a full disk the filter stays (orbax's threads are still
    winding down, and the process ends with that error)."""

    def __init__(self):
        self._hook = None

    def _drop_record(self, record: logging.LogRecord) -> bool:
        text = record.getMessage()
        if record.exc_info and record.exc_info[1] is not None:
            text += str(record.exc_info[1])
        return not any(t in text for t in _DISK_FULL_TEXTS)

    def _unraisable(self, info) -> None:
        exc = info.exc_value
        if isinstance(exc, RuntimeError) and str(exc) == "Event loop is closed":
            return
        if exc is not None and _is_disk_full(exc):
            return
        self._hook(info)

    def __enter__(self) -> _QuietDiskFull:
        self._hook = sys.unraisablehook
        sys.unraisablehook = self._unraisable
        for name in _NOISY_LOGGERS:
            logging.getLogger(name).addFilter(self._drop_record)
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc is not None and _is_disk_full(exc):
            # the failed write's coroutines are collected at exit, never awaited: Python
            # warns of each (with a tracemalloc hint) after the one error line
            warnings.filterwarnings("ignore", message="coroutine .* was never awaited",
                                    category=RuntimeWarning)
            return
        sys.unraisablehook = self._hook
        for name in _NOISY_LOGGERS:
            logging.getLogger(name).removeFilter(self._drop_record)


def _is_disk_full(exc: BaseException) -> bool:
    """Whether a full disk (or quota) is behind `exc`, anywhere in its chain: orbax and
    tensorstore wrap the OSError, or only keep its text (RESOURCE_EXHAUSTED ...)."""
    seen: set[int] = set()
    todo: list[BaseException] = [exc]
    while todo:
        e = todo.pop()
        if id(e) in seen:
            continue
        seen.add(id(e))
        if isinstance(e, OSError) and e.errno in (errno.ENOSPC, errno.EDQUOT):
            return True
        if "No space left on device" in str(e) or "Disk quota exceeded" in str(e):
            return True
        todo += [c for c in (e.__cause__, e.__context__) if c is not None]
        todo += list(getattr(e, "exceptions", ()))
    return False


def split_state(state: TrainState) -> dict[str, dict]:
    """TrainState -> the checkpoint's `variables` and `train` items."""
    return {"variables": {"params": state.params, "batch_stats": state.batch_stats},
            "train": {"step": state.step, "opt_state": state.opt_state}}


def join_state(variables: dict, train: dict) -> TrainState:
    return TrainState(step=train["step"], params=variables["params"],
                      batch_stats=variables.get("batch_stats") or {},
                      opt_state=train["opt_state"])


def _shapes(tree: Any) -> Any:
    # A target leaf without a sharding (an eval_shape tree) restores onto this process's
    # first device: orbax would otherwise use the saved sharding, which names devices of
    # other processes when several processes wrote the checkpoint.
    here = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])

    def one(x: Any) -> Any:
        s = ocp.utils.to_shape_dtype_struct(x)
        if isinstance(s, jax.ShapeDtypeStruct) and s.sharding is None:
            return jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=here)
        return s

    return jax.tree.map(one, tree)


def _restore_other_process_count(step_dir: Path, iterator: Any) -> bool:
    """A checkpoint of N processes resumed by M != N: grain keeps one file per process
    (`process_<i>-of-<N>.json`) and looks only for its own count's. Every process's state
    is the same here (the shards advance together, one batch each per step:
    data/pipeline.py), so process 0's sets the iterator. False when this count's file
    exists (grain's handler reads it) or there is none to use."""
    folder = step_dir / "data"
    own = folder / f"process_{jax.process_index()}-of-{jax.process_count()}.json"
    saved = sorted(folder.glob("process_0-of-*.json"))
    if own.exists() or not saved:
        return False
    iterator.set_state(json.loads(saved[0].read_text()))
    return True


def _legacy_decode(state: Any) -> Any:
    """The earlier layout's JSON iterator state -> grain's (bytes were latin-1 text)."""
    if isinstance(state, dict):
        if set(state) == {"__bytes__"}:
            return state["__bytes__"].encode("latin-1")
        return {k: _legacy_decode(v) for k, v in state.items()}
    if isinstance(state, list):
        return [_legacy_decode(v) for v in state]
    return state
