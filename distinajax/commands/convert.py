"""The convert command line: PyTorch weights into a DistinaNet run folder, a run exported
for inference, ImageNet weights fetched (the work is in distinajax.interop).

    python -m distinajax.convert SRC --out DIR [--config PRESET] [--depth 101]
        [--variant distinanet|bboxext|retinanet] [--distance-head base|deep|bottleneck|cbam|
        dynamicbranching] [--num-classes 8] [--backbone-only | --mode full|detection|auto]
        [--dont-load REGEX ...] [--non-strict] [--set section.key=value ...] [--overwrite]

    python -m distinajax.convert export --workdir RUN --out model.jaxexport
        [--checkpoint best|latest|STEP] [--platforms cpu,cuda]

    python -m distinajax.convert fetch-weights --depth 101 [--file resnet101-63fe2227.pth]

SRC is a `.safetensors`, `.npz` or `.pth`/`.pt` file (read without torch; a pickle can never
run code), an http(s) or `file://` URL, or `imagenet` (torchvision's ImageNet ResNet for
--depth, downloaded and cached once): a torchvision ImageNet ResNet, or a whole
yhenon/pytorch-retinanet or DistinaNet model. A backbone-only (ImageNet) checkpoint imports
the ResNet and leaves the rest fresh. Fields the checkpoint determines (depth, classes,
variant, distance head, widths) are read from it unless given.
DIR becomes a run folder (config.json, checkpoints/ with step 0 marked best, import.json):
`python evaluate.py --workdir DIR` evaluates it, and `--set model.backbone_weights=DIR`
initialises a training run from it. `fetch-weights` downloads (or, with --file, places a
file downloaded elsewhere into) the ImageNet weights cache, verified. See docs/interop.md.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from distinajax import config as config_lib
from distinajax.commands import common
from distinajax.config import ConfigError
from distinajax.errors import UserError, cli_entry

PROG = "python -m distinajax.convert"


def _import_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG,
        description="Convert PyTorch weights into a DistinaNet run folder "
                    f"(or: `{PROG} export --help`, `{PROG} fetch-weights --help`).")
    p.add_argument("src", help=".safetensors, .npz or .pth/.pt weights file, an http(s) or "
                               "file:// URL, or 'imagenet' (torchvision's, for --depth)")
    p.add_argument("--out", required=True, help="output folder (a run directory)")
    common.add_config(p, default=None, note="default: the built-in defaults")
    p.add_argument("--depth", type=int, default=None, help="ResNet depth (default: inferred)")
    p.add_argument("--variant", default=None, choices=config_lib.VARIANTS)
    p.add_argument("--distance-head", default=None, choices=config_lib.DISTANCE_HEADS)
    p.add_argument("--num-classes", type=int, default=None)
    p.add_argument("--norm", default=None, choices=config_lib.NORMS,
                   help="backbone norm (frozen or batch keep ImageNet statistics)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--backbone-only", action="store_true",
                   help="import only the ResNet (ImageNet weights); the rest starts fresh")
    g.add_argument("--mode", default=None, choices=("full", "detection", "auto"),
                   help="full (default; a backbone-only checkpoint imports the backbone): "
                        "everything must fit; detection: heads that differ (e.g. classes) "
                        "start fresh; auto: backbone for ImageNet, else detection")
    p.add_argument("--dont-load", action="append", default=[], metavar="REGEX",
                   help="leave variables whose path (classification/output/kernel) or torch "
                        "key fully matches fresh (repeatable)")
    p.add_argument("--non-strict", action="store_true",
                   help="report missing/unexpected/mis-shaped keys instead of failing")
    p.add_argument("--no-infer", action="store_true",
                   help="do not read model fields from the checkpoint")
    common.add_set(p, note="wins over the preset, the checkpoint and the flags")
    p.add_argument("--overwrite", action="store_true",
                   help="DIR holds a run or converted model: move it aside to "
                        "DIR.replaced-TIME (nothing is deleted) and write the new one")
    return p


def _export_parser() -> argparse.ArgumentParser:
    from distinajax.interop.export import PLATFORMS as EXPORT_PLATFORMS

    p = argparse.ArgumentParser(
        prog=f"{PROG} export",
        description="Export a run's whole inference (forward, top-k decode, class-wise "
                    "device NMS at the run's eval thresholds) with jax.export.")
    common.add_workdir(p, required=True, note="written by train.py or convert")
    p.add_argument("--out", required=True, help="output file, e.g. model.jaxexport")
    common.add_checkpoint(p)
    p.add_argument("--platforms", default="cpu,cuda",
                   help="comma-separated jax.export platforms, of "
                        f"{', '.join(EXPORT_PLATFORMS)} (default cpu,cuda)")
    common.add_set(p, note=f"{common.TRAINED_SET_NOTE}; eval.* is baked into the export's "
                           "NMS, e.g. eval.score_threshold=0.3")
    return p


def resolve_import_config(args: argparse.Namespace, state_dict: dict,
                          log=print) -> config_lib.Config:
    """Preset, then what the checkpoint implies, then the flags, then --set."""
    from distinajax.interop.torch_import import infer_model_config, is_backbone_only

    cfg = common.preset_config(args, default=None)
    model: dict = {}
    if not args.no_infer:
        inferred = infer_model_config(state_dict, cfg.anchors.num_anchors)
        if args.backbone_only or is_backbone_only(state_dict):
            inferred = {k: v for k, v in inferred.items() if k in ("depth", "backbone_width")}
        else:  # a reference detector's distances are plain metres at every level
            paper = {"distance_output_scale": 1.0, "distance_level_factor": 1.0,
                     "distance_position": "none"}
            inferred.update({k: v for k, v in paper.items() if getattr(cfg.model, k) != v})
        if inferred:
            log("from the checkpoint: " + ", ".join(f"{k}={v}" for k, v in inferred.items()))
        model.update(inferred)
    flags = {"depth": args.depth, "variant": args.variant, "distance_head": args.distance_head,
             "num_classes": args.num_classes, "norm": args.norm}
    model.update({k: v for k, v in flags.items() if v is not None})
    cfg = common.with_data_and_sets(config_lib.replace(cfg, model=model), args)
    n = cfg.model.num_classes
    sets = common.overrides(args)
    if len(cfg.data.classes) != n and not any(s.startswith("data.classes=") for s in sets):
        names = tuple(f"class{i}" for i in range(n))
        log(f"note: {n} classes but data.classes has {len(cfg.data.classes)} names; using "
            f"{names[0]}..{names[-1]} (pass --set data.classes=a,b,... to name them)")
        cfg = config_lib.replace(cfg, data={"classes": names})
    return cfg


def _source_path(args: argparse.Namespace, log) -> Path:
    """SRC as a local file: `imagenet` and URLs through the weights cache."""
    from distinajax.interop import weights as weights_lib

    if not weights_lib.is_remote(args.src):
        return Path(args.src)
    depth = args.depth
    if depth is None:
        depth = common.with_data_and_sets(common.preset_config(args, None), args).model.depth
    return weights_lib.resolve(args.src, depth, log=log)


def _entries(folder: Path) -> list[Path]:
    """What `folder` holds (sorted), [] when it is absent or empty."""
    return sorted(folder.iterdir()) if folder.is_dir() else []


def import_main(argv: Sequence[str], log=print) -> int:
    args = _import_parser().parse_args(list(argv))
    from distinajax.interop.torch_import import (
        WeightImportError,
        convert_state_dict,
        is_backbone_only,
        load_state_dict,
        model_variables,
    )
    from distinajax.runs.folder import save_converted

    out = Path(args.out)
    # Anything already in --out may be the user's (a config.json of their own, a run): the
    # conversion writes only into a new or empty folder, or moves the old one aside.
    held = _entries(out)
    if held and not args.overwrite:
        print(f"error: {out} is not empty (holds {held[0].name}"
              f"{f' and {len(held) - 1} more' if len(held) > 1 else ''}); convert writes "
              "only into a new or empty folder: choose another --out, or pass --overwrite "
              f"to move {out} aside to {out.name}.replaced-TIME (nothing is deleted)",
              file=sys.stderr)
        return 2
    try:
        src = _source_path(args, log)
        sd = load_state_dict(src)
        cfg = resolve_import_config(args, sd, log)
        if args.backbone_only:
            mode = "backbone"
        elif args.mode is None and is_backbone_only(sd):
            mode = "backbone"
            log("a backbone-only (ImageNet) checkpoint: importing the ResNet; the FPN and "
                "heads start fresh")
        else:
            mode = args.mode or "full"
        # Shapes first: a checkpoint that does not fit fails before any init compute.
        variables, report = convert_state_dict(
            sd, model_variables(cfg, abstract=True), mode=mode, dont_load=args.dont_load,
            strict=not args.non_strict, source=str(args.src),
            fresh_init=lambda: model_variables(cfg))
        if args.overwrite and held:
            # only after the conversion worked; moved, never deleted (it may be a training
            # run's folder with its best checkpoint)
            from distinajax.files import move_aside

            log(f"--overwrite: moved the previous {out} to {move_aside(out)}")
        save_converted(out, variables, cfg, report)
    except (UserError, WeightImportError, ConfigError, FileNotFoundError, FileExistsError,
            ValueError) as e:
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
    from distinajax.interop.export import PLATFORMS, export_inference
    from distinajax.runs.folder import restore_run

    platforms = tuple(p.strip() for p in args.platforms.split(",") if p.strip())
    unknown = [p for p in platforms if p not in PLATFORMS]
    if unknown or not platforms:
        print(f"error: --platforms {args.platforms!r}: "
              + (f"unknown {', '.join(unknown)}; " if unknown else "")
              + f"valid platforms: {', '.join(PLATFORMS)} (comma-separated, e.g. cpu,cuda)",
              file=sys.stderr)
        return 2
    try:
        config = common.trained_run_config(args, "convert export")
        config, model, variables, step = restore_run(args.workdir, args.checkpoint, config)
        path = export_inference(variables, config, args.out, platforms=platforms,
                                model=model)
    except (UserError, ConfigError, FileNotFoundError, ValueError, ImportError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    log(f"exported {args.workdir} step {step} for {list(platforms)} -> {path} "
        f"(canvas {tuple(config.data.canvas)}, batch size symbolic; device NMS: score > "
        f"{config.eval.score_threshold}, IoU {config.eval.nms_iou}, "
        f"{config.eval.max_detections} per image)")
    return 0


def _fetch_parser() -> argparse.ArgumentParser:
    from distinajax.interop import weights as weights_lib

    p = argparse.ArgumentParser(
        prog=f"{PROG} fetch-weights",
        description="Download torchvision's ImageNet ResNet weights into the cache "
                    f"({weights_lib.cache_dir()}, ${weights_lib.ENV_DIR}), verified and "
                    "converted, or place a file downloaded elsewhere there (--file). Then "
                    "--set model.backbone_weights=imagenet uses it without a network.")
    p.add_argument("--depth", type=int, required=True,
                   choices=sorted(weights_lib.IMAGENET_FILES), help="ResNet depth")
    p.add_argument("--file", default=None,
                   help="a downloaded copy of the published file (e.g. resnet101-63fe2227.pth)"
                        "; its sha256 is checked against the published name")
    return p


def fetch_main(argv: Sequence[str], log=print) -> int:
    args = _fetch_parser().parse_args(list(argv))
    from distinajax.interop import weights as weights_lib
    from distinajax.interop.errors import WeightImportError

    try:
        if args.file:
            path = weights_lib.place_imagenet_file(args.depth, args.file, log=log)
        else:
            path = weights_lib.imagenet_weights(args.depth, log=log)
    except (UserError, WeightImportError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    log(f"ImageNet ResNet-{args.depth} ready: {path} (--set model.backbone_weights=imagenet "
        f"--set model.depth={args.depth})")
    return 0


@cli_entry(PROG)
def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["export"]:
        return export_main(argv[1:])
    if argv[:1] == ["fetch-weights"]:
        return fetch_main(argv[1:])
    if argv[:1] == ["import"]:  # optional explicit verb
        argv = argv[1:]
    return import_main(argv)

