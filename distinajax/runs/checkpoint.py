"""Orbax checkpoints: train state, data-iterator state and loop bookkeeping, latest + best.

The best checkpoint is orbax's own record: each validated step stores its metrics inside
the step folder, which orbax finalises atomically with the state, and the best step is
recomputed from those metrics (`best_fn`). There is no second "best" file that a kill
between two writes could leave pointing at nothing.

`max_to_keep` with `best_fn` alone can delete the newest checkpoint when it is not among
the best; a preservation policy that is the union of LatestN and BestN keeps both.

Every checkpoint's meta carries a SHA-256 digest of the state's bytes, computed before the
write and verified after each restore: damaged bytes that still decode (a flipped block
of a float array loads as NaNs or noise) are detected, not trained or evaluated on.
"""

from __future__ import annotations

import hashlib
import logging
import shutil
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp
from orbax.checkpoint.checkpoint_managers import preservation_policy as pp

from distinajax.config import metric_mode
from distinajax.errors import UserError

log = logging.getLogger(__name__)

DIGEST_KEY = "state_sha256"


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
                get_metric_fn=lambda m: sign * float(m[metric]),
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
        self.manager = ocp.CheckpointManager(
            self.directory, options=options, item_names=("state", "data", "meta")
        )

    def save(self, step: int, state: Any, data_state: dict, meta: dict,
             metrics: dict | None = None) -> None:
        meta = {**meta, DIGEST_KEY: state_digest(state)}
        args = ocp.args.Composite(
            state=ocp.args.StandardSave(state),
            data=ocp.args.JsonSave(data_state),
            meta=ocp.args.JsonSave(meta),
        )
        clean = None
        if metrics is not None and metrics.get(self.metric) is not None:
            clean = {self.metric: float(metrics[self.metric])}
        self.manager.save(step, args=args, metrics=clean, force=True)
        self.manager.wait_until_finished()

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

    def restore(self, step: int, abstract_state: Any) -> tuple[Any, dict, dict]:
        """-> (state, data state, meta); CheckpointError when the step is damaged."""
        where = self.directory / str(step)
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, abstract_state)
        try:
            out = self.manager.restore(step, args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract),
                data=ocp.args.JsonRestore(),
                meta=ocp.args.JsonRestore(),
            ))
        except Exception as e:  # noqa: BLE001 - the storage layers raise many types
            first = str(e).strip().splitlines()[0][:300] if str(e).strip() else ""
            raise CheckpointError(
                f"checkpoint {where} cannot be read ({type(e).__name__}: {first}); it is "
                "damaged or incomplete: use another step (--checkpoint latest|best|STEP)"
            ) from e
        state, meta = out["state"], out["meta"] or {}
        expected = meta.get(DIGEST_KEY)
        if expected is None:
            log.warning("checkpoint %s has no state digest (written by an older version); "
                        "not verified", where)
        elif state_digest(state) != expected:
            raise CheckpointError(
                f"checkpoint {where} is damaged: its state does not match the SHA-256 "
                "written with it; use another step (--checkpoint latest|best|STEP)")
        return state, out["data"], meta

    def restore_latest_good(self, abstract_state: Any) -> tuple[int, Any, dict, dict] | None:
        """Newest checkpoint that restores and verifies; a damaged one is reported, moved
        aside (kept for inspection) and the previous one tried."""
        for step in reversed(self.steps()):
            try:
                state, data, meta = self.restore(step, abstract_state)
                return step, state, data, meta
            except CheckpointError as e:
                aside = self._move_aside(step)
                print(f"WARNING: checkpoint step {step} is corrupt or partial ({e}); moved to "
                      f"{aside}; using the previous one")
        return None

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
