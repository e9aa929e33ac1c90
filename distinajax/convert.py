"""Convert PyTorch weights into a DistinaNet run folder, or export a run for inference.

    python -m distinajax.convert SRC --out DIR [--config PRESET] [--depth 101]
        [--variant distinanet|bboxext] [--distance-head base|deep|bottleneck|cbam|
        dynamicbranching] [--num-classes 8] [--backbone-only | --mode full|detection|auto]
        [--dont-load REGEX ...] [--non-strict] [--set section.key=value ...] [--overwrite]

    python -m distinajax.convert export --workdir RUN --out model.jaxexport
        [--checkpoint best|latest|STEP] [--platforms cpu,cuda]

SRC is a `.safetensors`, `.npz` or `.pth`/`.pt` (needs torch) file: a torchvision ImageNet
ResNet, or a whole yhenon/pytorch-retinanet or DistinaNet model. Fields the checkpoint
determines (depth, classes, variant, distance head, widths) are read from it unless given.
DIR becomes a run folder (config.json, checkpoints/ with step 0 marked best, import.json):
`python evaluate.py --workdir DIR` evaluates it, and `--set model.backbone_weights=DIR`
initialises a training run from it. See docs/interop.md.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from collections.abc import Sequence
from pathlib import Path

from distinajax import config as config_lib
from distinajax.config import ConfigError


def _import_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m distinajax.convert",
        description="Convert PyTorch weights into a DistinaNet run folder "
                    "(or: `python -m distinajax.convert export --help`).")
    p.add_argument("src", help=".safetensors, .npz or .pth/.pt weights file")
    p.add_argument("--out", required=True, help="output folder (a run directory)")
    p.add_argument("--config", default=None,
                   help="preset in configs/ or a .py path (default: the built-in defaults)")
    p.add_argument("--depth", type=int, default=None, help="ResNet depth (default: inferred)")
    p.add_argument("--variant", default=None, choices=config_lib.VARIANTS)
    p.add_argument("--distance-head", default=None, choices=config_lib.DISTANCE_HEADS)
    p.add_argument("--num-classes", type=int, default=None)
    p.add_argument("--norm", default=None, choices=config_lib.NORMS,
                   help="backbone norm (frozen or batch keep ImageNet statistics)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--backbone-only", action="store_true",
                   help="import only the ResNet (ImageNet weights); the rest starts fresh")
    g.add_argument("--mode", default="full", choices=("full", "detection", "auto"),
                   help="full: everything must fit; detection: heads that differ (e.g. "
                        "classes) start fresh; auto: backbone for ImageNet, else detection")
    p.add_argument("--dont-load", action="append", default=[], metavar="REGEX",
                   help="leave variables whose path (classification/output/kernel) or torch "
                        "key fully matches fresh (repeatable)")
    p.add_argument("--non-strict", action="store_true",
                   help="report missing/unexpected/mis-shaped keys instead of failing")
    p.add_argument("--no-infer", action="store_true",
                   help="do not read model fields from the checkpoint")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a config field (repeatable; wins over everything)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace DIR/checkpoints if it exists")
    return p


def _export_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m distinajax.convert export",
        description="Export a run's inference function (forward + top-k decode) with "
                    "jax.export; NMS stays on the host.")
    p.add_argument("--workdir", required=True, help="run folder (train.py or convert)")
    p.add_argument("--out", required=True, help="output file, e.g. model.jaxexport")
    p.add_argument("--checkpoint", default="best", help="best, latest or a step number")
    p.add_argument("--platforms", default="cpu,cuda",
                   help="comma-separated jax.export platforms (default cpu,cuda)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override an eval field, e.g. eval.pre_nms_topk=500")
    return p


def resolve_import_config(args: argparse.Namespace, state_dict: dict,
                          log=print) -> config_lib.Config:
    """Preset, then what the checkpoint implies, then the flags, then --set."""
    from distinajax.interop.torch_import import infer_model_config

    cfg = config_lib.load_preset(args.config) if args.config else config_lib.Config()
    model: dict = {}
    if not args.no_infer:
        inferred = infer_model_config(state_dict, cfg.anchors.num_anchors)
        if args.backbone_only:
            inferred = {k: v for k, v in inferred.items() if k == "depth"}
        if inferred:
            log("from the checkpoint: " + ", ".join(f"{k}={v}" for k, v in inferred.items()))
        model.update(inferred)
    flags = {"depth": args.depth, "variant": args.variant, "distance_head": args.distance_head,
             "num_classes": args.num_classes, "norm": args.norm}
    model.update({k: v for k, v in flags.items() if v is not None})
    cfg = config_lib.replace(cfg, model=model)
    cfg = config_lib.apply_overrides(cfg, args.set)
    n = cfg.model.num_classes
    if len(cfg.data.classes) != n and not any(s.startswith("data.classes=") for s in args.set):
        names = tuple(f"class{i}" for i in range(n))
        log(f"note: {n} classes but data.classes has {len(cfg.data.classes)} names; using "
            f"{names[0]}..{names[-1]} (pass --set data.classes=a,b,... to name them)")
        cfg = config_lib.replace(cfg, data={"classes": names})
    return cfg


def import_main(argv: Sequence[str], log=print) -> int:
    args = _import_parser().parse_args(list(argv))
    from distinajax.interop.torch_import import (
        MissingTorchError,
        WeightImportError,
        convert_state_dict,
        load_state_dict,
        model_variables,
        save_converted,
    )

    out = Path(args.out)
    ckpts = out / "checkpoints"
    if ckpts.exists() and any(ckpts.iterdir()) and not args.overwrite:
        print(f"error: {ckpts} already holds checkpoints; choose another --out or pass "
              "--overwrite", file=sys.stderr)
        return 2
    try:
        sd = load_state_dict(args.src)
        cfg = resolve_import_config(args, sd, log)
        mode = "backbone" if args.backbone_only else args.mode
        # Shapes first: a checkpoint that does not fit fails before any init compute.
        variables, report = convert_state_dict(
            sd, model_variables(cfg, abstract=True), mode=mode, dont_load=args.dont_load,
            strict=not args.non_strict, source=str(args.src),
            fresh_init=lambda: model_variables(cfg))
        if args.overwrite and ckpts.exists():
            shutil.rmtree(ckpts)  # only after the conversion worked
        save_converted(out, variables, cfg, report)
    except (WeightImportError, MissingTorchError, ConfigError, FileNotFoundError,
            FileExistsError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    log(report.summary())
    m = cfg.model
    log(f"wrote {out}: ResNet-{m.depth} {m.variant}"
        + (f" ({m.distance_head} distance head)" if m.variant == "distinanet" else "")
        + f", {m.num_classes} classes. Evaluate: python evaluate.py --workdir {out}; "
        f"train from it: python train.py --set model.backbone_weights={out}")
    return 0


def export_main(argv: Sequence[str], log=print) -> int:
    args = _export_parser().parse_args(list(argv))
    from distinajax.evaluation.runner import restore_run
    from distinajax.interop.export import export_inference

    try:
        config = config_lib.load(Path(args.workdir) / "config.json")
        config = config_lib.apply_overrides(config, args.set)
        config, model, state, step = restore_run(args.workdir, args.checkpoint, config)
        platforms = tuple(p.strip() for p in args.platforms.split(",") if p.strip())
        path = export_inference(state.variables(), config, args.out, platforms=platforms,
                                model=model)
    except (ConfigError, FileNotFoundError, ValueError, ImportError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    log(f"exported {args.workdir} step {step} for {list(platforms)} -> {path} "
        f"(canvas {tuple(config.data.canvas)}, batch size symbolic)")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["export"]:
        return export_main(argv[1:])
    if argv[:1] == ["import"]:  # optional explicit verb
        argv = argv[1:]
    return import_main(argv)


if __name__ == "__main__":
    raise SystemExit(main())
