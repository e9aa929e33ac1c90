"""Run folders: what a train.py run (or a converted checkpoint) leaves on disk, and back.

A run folder holds `config.json`, `checkpoints/<step>` (orbax: the train state, the data
iterator state and bookkeeping, with a SHA-256 of the state) and, for a converted
checkpoint, `import.json` (the import report). This module restores them for inference
or fine-tuning, writes converted weights as such a folder, and initialises a new run from
any weight source (`model.backbone_weights`). It knows models, weight files and
checkpoints; it never imports training or evaluation.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp

from distinajax import config as config_lib
from distinajax.config import Config
from distinajax.files import atomic_write_text
from distinajax.interop import weights as weights_lib
from distinajax.interop.torch_import import (
    IMPORT_FILE,
    ImportReport,
    convert_state_dict,
    infer_distance_head,
    leaf_maps,
    load_state_dict,
    variables_to_state_dict,
)
from distinajax.models import build_model, conv_tuner
from distinajax.optim import make_optimizer
from distinajax.runs.checkpoint import Checkpointer
from distinajax.runs.run_folder import RunFolder
from distinajax.runs.state import TrainState, create_train_state


def restore_run(workdir: str | Path, checkpoint: str | int = "best",
                config: Config | None = None, use_record: bool = True,
                ) -> tuple[Config, Any, dict, int]:
    """-> (config, model, variables {'params', 'batch_stats'}, step) of a train.py run (or
    converted) folder, for inference: the optimiser state is never read. use_record: the
    model will compile the convolution forms the run recorded (`conv_impl=auto`); False
    where only the variables are wanted (weights for another run)."""
    workdir = Path(workdir)
    cfg_path = RunFolder(workdir).config
    if not cfg_path.exists():
        raise FileNotFoundError(f"{cfg_path} not found: is {workdir} a train.py run directory?")
    config = config or config_lib.load(cfg_path)
    if use_record and config.model.conv_impl == "auto":  # the forms the run trained with
        conv_tuner.TUNER.load_recorded(workdir)
    model = build_model(config.model, config.anchors.num_anchors)
    dummy = jax.ShapeDtypeStruct((1, *config.data.canvas, 3), jnp.float32)
    # Shapes only, no init compute, and with lax's convolutions: every conv_impl has the
    # same parameters, and `auto` would plan (even time) batch-1 shapes nothing runs.
    shaped = build_model(config_lib.replace(config, model={"conv_impl": "xla"}).model,
                         config.anchors.num_anchors)
    abstract = jax.eval_shape(lambda k, x: shaped.init(k, x, train=False),
                              jax.random.key(0), dummy)
    ckpt = Checkpointer(RunFolder(workdir).checkpoints, metric=config.train.early_stop_metric,
                        mode=config.train.early_stop_mode)
    try:
        step = ckpt.resolve(checkpoint)
        variables, _ = ckpt.restore_variables(step, abstract)
    finally:
        ckpt.close()
    if not variables.get("batch_stats"):
        variables = {"params": variables["params"]}  # as model.init gives for such models
    return config, model, variables, step


def restore_train_state(workdir: str | Path, checkpoint: str | int = "latest",
                        config: Config | None = None) -> tuple[Config, TrainState, int]:
    """-> (config, full train state incl. optimiser state, step) of a train.py run."""
    workdir = Path(workdir)
    config = config or config_lib.load(RunFolder(workdir).config)
    tx, _ = make_optimizer(config.optim, 1)
    abstract = jax.eval_shape(lambda k: create_train_state(config, tx, k)[1], jax.random.key(0))
    ckpt = Checkpointer(RunFolder(workdir).checkpoints, metric=config.train.early_stop_metric,
                        mode=config.train.early_stop_mode)
    try:
        step = ckpt.resolve(checkpoint)
        state, _ = ckpt.restore(step, abstract)
    finally:
        ckpt.close()
    return config, state, step


def save_converted(directory: str | Path, variables: Mapping[str, Any], config: Any,
                   report: ImportReport | None = None) -> Path:
    """Writes a run-directory-like folder: config.json, an orbax TrainState at step 0
    (marked best, so `evaluate.py --workdir DIR` works) and import.json (the report)."""
    directory = Path(directory)
    ckpt_dir = RunFolder(directory).checkpoints
    if ckpt_dir.exists() and any(ckpt_dir.iterdir()):
        raise FileExistsError(f"{ckpt_dir} already holds checkpoints; choose another --out "
                              "(or pass --overwrite to the CLI)")
    directory.mkdir(parents=True, exist_ok=True)
    config_lib.save(config, RunFolder(directory).config)
    # The optimizer shapes opt_state; it must be the one a resumed fine-tune rebuilds.
    tx, _ = make_optimizer(config.optim, 1)
    params = variables["params"]
    state = TrainState(step=jnp.zeros((), jnp.int32), params=params,
                       batch_stats=variables.get("batch_stats", {}), opt_state=tx.init(params))
    tc = config.train
    ckpt = Checkpointer(ckpt_dir, metric=tc.early_stop_metric, mode=tc.early_stop_mode)
    # The worst possible value: any trained checkpoint in this folder later counts as better.
    worst = 1e30 if tc.early_stop_mode == "min" else -1e30
    rep = report.to_dict() if report is not None else {}
    meta = {"step": 0, "config_name": config.name, "converted_from": rep.get("source", ""),
            "import_mode": rep.get("mode", "")}
    try:
        ckpt.save(0, state, meta, metrics={tc.early_stop_metric: worst})
    finally:
        ckpt.close()
    atomic_write_text(directory / IMPORT_FILE, json.dumps(rep, indent=1) + "\n")
    return directory


def _is_run_dir(path: Path) -> bool:
    folder = RunFolder(path)
    return path.is_dir() and folder.config.exists() and folder.checkpoints.is_dir()


def load_converted(directory: str | Path, checkpoint: str | int = "best") -> dict:
    """The {'params', 'batch_stats'} of a folder written by `distinajax.convert` (or any
    train.py run directory), from its `checkpoint` (best, latest or a step)."""

    directory = Path(directory)
    if not _is_run_dir(directory):
        raise FileNotFoundError(f"{directory} is not a converted/run folder (needs config.json "
                                "and checkpoints/)")
    try:
        _, _, variables, _ = restore_run(directory, checkpoint, use_record=False)
    except FileNotFoundError:
        if checkpoint != "best":
            raise
        # a run that never validated
        _, _, variables, _ = restore_run(directory, "latest", use_record=False)
    return variables


def read_import_report(directory: str | Path) -> ImportReport | None:
    p = Path(directory) / IMPORT_FILE
    return ImportReport.from_dict(json.loads(p.read_text())) if p.exists() else None


def init_variables_from(
    path: str | Path,
    config: Any,
    template_variables: Mapping[str, Any],
    *,
    mode: str = "auto",
    dont_load: Sequence[str] = (),
    strict: bool = True,
    log: Callable[[str], None] | None = print,
) -> dict:
    """Training-time initialisation from `path` -> variables shaped like the template.

    path: `imagenet` (torchvision's published ImageNet weights for `config.model.depth`:
      downloaded once, verified, cached and converted, see `interop.weights`; the backbone
      only), an http(s) or `file://` URL, a folder written by `python -m distinajax.convert`
      (or a train.py run: fine-tune from it), or a weights file (.safetensors, .npz,
      .pth/.pt; read without torch, a pickle can never run code).
    config: the run's Config (its depth names the ImageNet file, its distance head the
      table to use).
    template_variables: the freshly initialised {'params', 'batch_stats'} of the run's
      model; whatever the source does not provide stays as it is there.
    mode: see `convert_state_dict`; `auto` imports the backbone of an ImageNet file and
      everything that fits of a detector (heads of other shapes start fresh). From a
      converted folder, arrays that were random there (not imported) are never copied.
    """

    spec = str(path)
    source = spec
    if weights_lib.is_remote(spec):
        depth = getattr(getattr(config, "model", None), "depth", None)
        path = weights_lib.resolve(spec, depth, log=log)
        if spec.strip().lower() == weights_lib.IMAGENET:
            mode = "backbone"  # an ImageNet classifier: nothing else of the detector
            source = f"imagenet ({weights_lib.imagenet_file(depth)}, cached at {path})"
    path = Path(path)
    if path.is_dir():
        source_vars = load_converted(path)
        # Through torch names, so one set of rules (modes, checks, report) serves both.
        sd = variables_to_state_dict(source_vars, backbone_prefix="", reference_biases=False)
        prior = read_import_report(path)
        if prior is not None:  # a converted folder: what was random there is not a weight
            src_names = {lm.name: lm.torch[0] for lm in leaf_maps(source_vars)}
            for flax_name, _ in prior.fresh:
                sd.pop(src_names.get(flax_name, ""), None)
    else:
        sd = load_state_dict(path)
        if source == spec:
            source = str(path)
    kind = infer_distance_head(template_variables)
    want = getattr(getattr(config, "model", None), "distance_head", kind)
    if kind is not None and want != kind:
        raise ValueError(f"template has a {kind!r} distance head but the config says {want!r}")
    variables, report = convert_state_dict(
        sd, template_variables, mode=mode, dont_load=dont_load, strict=strict,
        distance_head=kind, source=source)
    if log is not None:
        log(report.summary())
    return variables
