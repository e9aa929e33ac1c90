"""Run logs: `metrics.jsonl` (every value with step and time), TensorBoard events, curves."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

from distinajax.files import atomic_write
from distinajax.runs.run_folder import RunFolder


def fmt_number(x: float | None, spec: str = ".3f") -> str:
    """A number for a log line or summary, rounded; n/a for a metric not computed."""
    return "n/a" if x is None else format(x, spec)


def _clean(v: Any) -> Any:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return v
    return f if math.isfinite(f) else None


class MetricsLogger:
    """Appends one JSON object per `write` to metrics.jsonl and mirrors scalars to
    TensorBoard (tensorboardX: no TensorFlow needed)."""

    def __init__(self, workdir: str | Path, tensorboard: bool = True):
        self.path = RunFolder(workdir).metrics
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = self.path.open("a")
        self._tb = None
        if tensorboard:
            from tensorboardX import SummaryWriter

            self._tb = SummaryWriter(str(Path(workdir) / "tensorboard"))

    def write(self, step: int, values: dict[str, Any], **extra: Any) -> None:
        rec = {"step": int(step), "time": time.time(), **extra}
        rec.update({k: _clean(v) for k, v in values.items()})
        try:
            self._file.write(json.dumps(rec) + "\n")
            self._file.flush()
        except OSError as e:  # a full disk: say which file (write() names none)
            raise OSError(e.errno, e.strerror or str(e), str(self.path)) from None
        if self._tb is not None:
            for k, v in values.items():
                f = _clean(v)
                if isinstance(f, float):
                    self._tb.add_scalar(k, f, int(step))

    def close(self) -> None:
        self._file.close()
        if self._tb is not None:
            self._tb.close()


def read_metrics(path: str | Path) -> list[dict]:
    p = Path(path)
    if not p.exists():
        return []
    out = []
    for line in p.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:  # a line cut by a kill mid-write
            continue
    return out


def plot_training_curves(metrics_path: str | Path, out_path: str | Path) -> Path | None:
    """Losses of training and validation, and validation distance metrics, as one PNG."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    recs = read_metrics(metrics_path)
    if not recs:
        return None
    fig = Figure(figsize=(13, 4), dpi=100)
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 3)

    def series(key):
        pts = [(r["step"], r[key]) for r in recs if r.get(key) is not None]
        return ([p[0] for p in pts], [p[1] for p in pts])

    for key in ("train/loss", "train/cls", "train/box", "train/distance"):
        xs, ys = series(key)
        if xs:
            axes[0].plot(xs, ys, label=key.split("/")[1], lw=1)
    axes[0].set_title("training losses")
    axes[0].set_yscale("log")
    for key in ("val/loss", "val/cls", "val/box", "val/distance"):
        xs, ys = series(key)
        if xs:
            axes[1].plot(xs, ys, marker="o", label=key.split("/")[1])
    axes[1].set_title("validation losses")
    for key in ("val/mae", "val/rmse", "val/mAP"):
        xs, ys = series(key)
        if xs:
            axes[2].plot(xs, ys, marker="o", label=key.split("/")[1])
    axes[2].set_title("validation metrics")
    for ax in axes:
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
        if ax.lines:
            ax.legend(fontsize=8)
    fig.tight_layout()
    out = Path(out_path)
    with atomic_write(out, "wb") as f:
        fig.savefig(f, format=out.suffix.lstrip(".") or "png")
    return out
