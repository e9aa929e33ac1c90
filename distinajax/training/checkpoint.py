"""Orbax checkpoints: train state, data-iterator state and loop bookkeeping, latest + best.

`max_to_keep` with `best_fn` alone can delete the newest checkpoint when it is not among
the best; a preservation policy that is the union of LatestN and BestN keeps both.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from pathlib import Path
from typing import Any

import jax
import orbax.checkpoint as ocp
from orbax.checkpoint.checkpoint_managers import preservation_policy as pp

log = logging.getLogger(__name__)


class Checkpointer:
    """Saves {state, data, meta} under `directory/<step>`; remembers the best step in
    `directory/best.json`."""

    def __init__(self, directory: str | Path, *, metric: str, mode: str = "min",
                 keep_latest: int = 2, async_save: bool = False):
        self.directory = Path(directory).absolute()
        self.metric, self.mode = metric, mode
        sign = -1.0 if mode == "min" else 1.0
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
            enable_async_checkpointing=async_save,
            create=True,
        )
        self.manager = ocp.CheckpointManager(
            self.directory, options=options, item_names=("state", "data", "meta")
        )

    @property
    def best_file(self) -> Path:
        return self.directory / "best.json"

    def save(self, step: int, state: Any, data_state: dict, meta: dict,
             metrics: dict | None = None) -> None:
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
        if clean is not None:
            best = self.best()
            better = best is None or (
                clean[self.metric] < best["value"] if self.mode == "min"
                else clean[self.metric] > best["value"]
            )
            if better:
                tmp = self.best_file.with_suffix(".tmp")
                tmp.write_text(json.dumps({"step": step, "metric": self.metric,
                                           "value": clean[self.metric]}))
                tmp.replace(self.best_file)  # atomic: a crash never leaves half a file

    def best(self) -> dict | None:
        if not self.best_file.exists():
            return None
        return json.loads(self.best_file.read_text())

    def steps(self) -> list[int]:
        self.manager.reload()
        return sorted(self.manager.all_steps())

    def resolve(self, which: str | int) -> int:
        """'latest', 'best' or a step number -> an existing step."""
        steps = self.steps()
        if not steps:
            raise FileNotFoundError(f"no checkpoint in {self.directory}")
        if which == "latest":
            return steps[-1]
        if which == "best":
            best = self.best()
            if best is None or best["step"] not in steps:
                raise FileNotFoundError(
                    f"no best checkpoint recorded in {self.directory} (steps: {steps})"
                )
            return int(best["step"])
        step = int(which)
        if step not in steps:
            raise FileNotFoundError(f"checkpoint step {step} not in {self.directory}: {steps}")
        return step

    def restore(self, step: int, abstract_state: Any) -> tuple[Any, dict, dict]:
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, abstract_state)
        out = self.manager.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract),
            data=ocp.args.JsonRestore(),
            meta=ocp.args.JsonRestore(),
        ))
        return out["state"], out["data"], out["meta"]

    def restore_latest_good(self, abstract_state: Any) -> tuple[int, Any, dict, dict] | None:
        """Newest checkpoint that restores; a corrupt or partial one is reported and skipped."""
        for step in reversed(self.steps()):
            try:
                state, data, meta = self.restore(step, abstract_state)
                return step, state, data, meta
            except Exception as e:  # noqa: BLE001 - any failure means: try the previous one
                log.warning("checkpoint %s/%d cannot be restored (%s: %s); trying the "
                            "previous one", self.directory, step, type(e).__name__, e)
                aside = self._move_aside(step)
                print(f"WARNING: checkpoint step {step} in {self.directory} is corrupt or "
                      f"partial ({type(e).__name__}: {e}); moved to {aside}; using the "
                      "previous one")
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
