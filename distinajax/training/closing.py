"""The few lines train.py ends with: what was trained on what, the test numbers beside the
pinhole prior's, where the pictures are, and what to run next.

A newcomer reads this and nothing else, so it names files that exist and commands that run
as printed (the run's own folder in each).
"""

from __future__ import annotations

import shlex
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from distinajax.config import Config
from distinajax.data.splits import split_path
from distinajax.training.logs import fmt_number

RULE = "-" * 78


def _count_lines(path: Path) -> int | None:
    try:
        return sum(1 for line in path.read_text(encoding="utf-8").splitlines() if line.strip())
    except OSError:
        return None


def _minutes(seconds: float) -> str:
    m, s = divmod(round(seconds), 60)
    return f"{m} min {s:02d} s" if m else f"{s} s"


def _what_data(config: Config, n_train: int | None) -> str:
    dc = config.data
    n = f"{n_train} " if n_train is not None else ""
    if dc.dataset == "synthetic":
        if dc.synthetic_mix == "quickstart":
            objects = "quickstart objects: Car, Pedestrian, Cyclist at 4-32 m"
        else:
            objects = "KITTI's classes, distances and counts"
        return f"{n}generated KITTI-format scenes ({objects})"
    return f"{n}frames of {dc.root or dc.cache_dir}"


def _what_model(config: Config) -> str:
    mc = config.model
    start = ("ImageNet weights" if mc.backbone_weights == "imagenet"
             else "weights from " + mc.backbone_weights if mc.backbone_weights
             else "from scratch")  # fmt: skip
    variant = "BBoxExt" if mc.variant == "bboxext" else f"{mc.distance_head} distance head"
    return f"ResNet-{mc.depth} DistinaNet ({variant}), {start}"


def closing_summary(config: Config, workdir: str | Path, summary: dict[str, Any],
                    results: dict[str, Any] | None, seconds: float | None = None,
                    *, commands: Sequence[str] | None = None) -> str:  # fmt: skip
    """The closing text of a training run.

    summary: `train_and_evaluate`'s summary; results: `evaluate_run`'s on the test split (None
    when it was skipped); seconds: the command's wall time; commands: the next commands
    (default: evaluate again, predict, train on KITTI with ImageNet weights).
    """
    run = Path(workdir)
    q = shlex.quote(str(run))
    n_train = _count_lines(split_path(run, config.data.train_split))
    best = summary.get("best") or {}
    took = f" in {_minutes(seconds)}" if seconds is not None else ""
    lines = [RULE, f"Trained {_what_model(config)}", f"  on {_what_data(config, n_train)}: "
             f"{summary.get('steps')} steps{took}; kept step {best.get('best_step')} "
             f"(best validation mAP {fmt_number(best.get('best'))})."]  # fmt: skip
    if results is not None:
        info = results.get("run", {})
        per = results.get("per_class", {})
        aps = ", ".join(f"{name} {fmt_number(p['AP'], '.2f')}" for name, p in per.items()
                        if p.get("has_gt"))  # fmt: skip
        pooled = results.get("distance", {}).get("pooled", {})
        prior = (results.get("pinhole_baseline") or {}).get("distance", {}).get("pooled", {})
        # a run that allows the split overlap (e.g. fitting 30 frames) was tested on frames
        # it trained on: the summary says so instead of "not used in training"
        seen = ("frames training also used (data.allow_split_overlap)"
                if results.get("split_overlap") else "frames not used in training")
        lines += [
            f"Test ({info.get('frames', '?')} {seen}): mAP "
            f"{fmt_number(results.get('mAP'))} at IoU 0.5 ({aps})",
            f"  distance MAE {fmt_number(pooled.get('MAE'), '.2f')} m on {pooled.get('count', 0)} "
            f"matched detections; the pinhole prior f*H_class/h_box on the same detections: "
            f"{fmt_number(prior.get('MAE'), '.2f')} m",
        ]
        out = Path(info.get("out_dir") or run / "eval_test")
        examples = info.get("examples") or []
        lines += [
            "Pictures:",
            f"  {run / 'training_curves.png'}   losses and validation mAP per step",
            f"  {out / 'pr_curves.png'}, {out / 'mae_by_distance.png'}",
        ]
        if examples:
            lines.append(f"  {Path(examples[0]).parent}/   {len(examples)} test frames "
                         "painted with detections (class, score, metres) over the truth")
        lines.append(f"  {out / 'results.json'}   every number above and more")
    else:
        lines += ["Test evaluation skipped (--no-eval).",
                  f"  {run / 'training_curves.png'}   losses and validation mAP per step"]
    if commands is None:
        commands = (
            f"python evaluate.py --workdir {q} --checkpoint best --split test"
            "   # evaluate again",
            f"python predict.py --workdir {q} IMAGE_OR_FOLDER --out predictions/"
            "   # detect and range",
            "python train.py --config distinanet --data /data/kitti/training"
            "   # KITTI, ImageNet weights",
        )
    lines += ["Next:"] + [f"  {c}" for c in commands] + [RULE]
    return "\n".join(lines)
