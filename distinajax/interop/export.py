"""`jax.export` of the whole inference: images -> detections after NMS, no model code.

The exported function is `(variables, images [b, H, W, 3] float32) -> {boxes [b, D, 4]
canvas px, scores [b, D], labels [b, D] int32, distances [b, D] metres, levels [b, D]
int32, valid [b, D] bool, and sigmas [b, D] metres with model.distance_uncertainty}`,
D = eval.max_detections: the forward pass, the device decode
of `distinajax.decode.make_decode_fn` (sigmoid, top-k T = min(pre_nms_topk, anchors *
classes), box decode) and the class-wise device NMS of `distinajax.nms` (eval.score_threshold,
eval.nms_iou), highest score first, padded where `valid` is False. The batch size `b` is
symbolic; the canvas (H, W) is fixed, because the anchors are computed for it.

A camera-aware model (`model.camera_aware`) exports `(variables, images, focal [b] float32)`:
focal is each image's focal length in pixels of the network input (its calib focal times
the resize factor to the canvas), and the distances and sigmas come out in metres of that
image (`distinajax.camera`); its meta has "camera_aware": true, the "reference_focal" and the
"focal_input" description. A plain model's export is what it was: no focal input, no keys.

File format (one `.npz` zip, read with `allow_pickle=False`): `__exported__` the
serialised `jax.export.Exported` (uint8), `__meta__` a JSON description (uint8), and the
weights as `params/...` / `batch_stats/...` arrays. Weights are arguments rather than
constants, so the StableHLO stays small and the weights can be swapped.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import traverse_util

from distinajax import config as config_lib
from distinajax import xla_options
from distinajax.config import Config
from distinajax.files import atomic_write
from distinajax.inference.program import make_inference_fn

# /2: the exported function includes the device NMS (outputs [b, D] with `valid`);
# /1 stopped at the top-k decode ([b, T]) and is no longer read.
FORMAT = "distinajax.jaxexport/2"
OLD_FORMATS = ("distinajax.jaxexport/1",)
PLATFORMS = ("cpu", "cuda", "rocm", "tpu")  # what jax.export lowers for
OUTPUTS = ("boxes", "scores", "labels", "distances", "levels", "valid")
# and with model.distance_uncertainty laplace|gaussian, sigma per detection (metres)
UNCERTAINTY_OUTPUTS = ("sigmas",)
# jax.default_backend() -> jax.export platform name.
_BACKEND_TO_PLATFORM = {"cpu": "cpu", "gpu": "cuda", "cuda": "cuda", "rocm": "rocm",
                        "tpu": "tpu"}


def output_names(config: Config) -> tuple[str, ...]:
    """The keys the exported function returns for this config (OUTPUTS, plus `sigmas` with
    model.distance_uncertainty)."""
    from distinajax.models.distinanet import has_uncertainty

    return OUTPUTS + (UNCERTAINTY_OUTPUTS if has_uncertainty(config.model) else ())


def export_inference(
    variables: dict,
    config: Config,
    path: str | Path,
    *,
    platforms: Sequence[str] = ("cpu", "cuda"),
    model: Any = None,
) -> Path:
    """Exports the jitted inference function for `platforms` and writes it with the weights.

    variables: {'params', 'batch_stats'} of the model `config.model` describes.
    platforms: jax.export platform names; lowering for one needs no such device here.
    -> the written path (suffix kept as given, e.g. `model.jaxexport`).
    """
    platforms = tuple(platforms)
    unknown = [p for p in platforms if p not in PLATFORMS]
    if unknown or not platforms:
        raise ValueError(f"export platforms {list(platforms)}: "
                         + (f"unknown {unknown}; " if unknown else "none given; ")
                         + f"valid: {', '.join(PLATFORMS)} (comma-separated)")
    _require_flatbuffers()
    h, w = config.data.canvas
    (b,) = jax.export.symbolic_shape("b")
    images = jax.ShapeDtypeStruct((b, h, w, 3), jnp.float32)
    # Weights as float32 numpy: the exported signature then never carries a device layout.
    variables = jax.tree.map(lambda x: np.asarray(jax.device_get(x)), variables)
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), variables)
    fn = jax.jit(make_inference_fn(config, model))
    camera = bool(config.model.camera_aware)
    inputs = (abstract, images) + ((jax.ShapeDtypeStruct((b,), jnp.float32),) if camera else ())
    exp = jax.export.export(fn, platforms=tuple(platforms))(*inputs)
    meta = {
        "format": FORMAT,
        "platforms": list(exp.platforms),
        "canvas": [h, w],
        "input": "images [b, H, W, 3] float32 RGB, (x / 255 - ImageNet mean) / std, "
                 "padded bottom/right with 0",
        "outputs": {k: str(v) for k, v in zip(
            sorted(output_names(config)), [a.str_short() for a in exp.out_avals],
            strict=True)},
        "class_names": list(config.data.classes),
        "pre_nms_topk": config.eval.pre_nms_topk,
        "nms": {"where": "device", "class_wise": True,
                "score_threshold": config.eval.score_threshold,
                "iou_threshold": config.eval.nms_iou,
                "max_detections": config.eval.max_detections},
        "eval": config_lib.to_dict(config)["eval"],
        "config": config_lib.to_dict(config),
        "jax_version": jax.__version__,
        "calling_convention_version": exp.calling_convention_version,
    }
    if camera:
        from distinajax.data.focal_sources import reference_focal

        meta["camera_aware"] = True
        meta["reference_focal"] = reference_focal(config.model, config.data)
        meta["focal_input"] = ("focal [b] float32: each image's focal length in pixels of "
                               "the network input (calib focal x resize scale to the canvas)")
    arrays = {"/".join(k): v for k, v in traverse_util.flatten_dict(variables).items()}
    arrays["__exported__"] = np.frombuffer(bytes(exp.serialize()), np.uint8)
    arrays["__meta__"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path, "wb") as f:  # np.savez on a path would append `.npz`
        np.savez(f, **arrays)
    return path


def _require_flatbuffers() -> None:
    try:
        import flatbuffers  # noqa: F401  (jax.export's serialisation needs it)
    except ImportError as e:
        raise ImportError("serialising a jax.export needs the 'flatbuffers' package: "
                          "pip install flatbuffers") from e


class ExportedInference:
    """A loaded export: `model(images)` -> detections (dict of jax arrays, [B, D] with
    `valid`), no model code involved."""

    def __init__(self, exported: jax.export.Exported, variables: dict, meta: dict):
        self.exported = exported
        self.meta = meta
        self.canvas: tuple[int, int] = tuple(meta["canvas"])
        self.class_names: list[str] = list(meta.get("class_names", []))
        self.platforms: tuple[str, ...] = tuple(exported.platforms)
        platform = _BACKEND_TO_PLATFORM.get(jax.default_backend(), jax.default_backend())
        if platform not in self.platforms:
            raise RuntimeError(f"this export runs on {list(self.platforms)}; the default JAX "
                               f"backend here is {platform!r} (re-export with it in "
                               "platforms)")
        self.variables = jax.device_put(variables)  # once: every call reuses them
        self.camera_aware = bool(meta.get("camera_aware", False))
        # Compiled as predict's forward is (memory scheduler, XLA's own CPU kernels or, for
        # a bfloat16 model, individual dots: distinajax.xla_options), whatever the exporting
        # run's settings were.
        dtype = meta.get("config", {}).get("model", {}).get("dtype", "float32")
        self._call = jax.jit(exported.call, compiler_options=xla_options.compiler_options(
            "auto", "auto", "inference", dtype=dtype))

    @property
    def config(self) -> Config:
        return config_lib.from_dict(self.meta["config"])

    def __call__(self, images: Any, focal: Any = None) -> dict[str, jax.Array]:
        """images [B, H, W, 3] float32 (normalised, on the canvas) -> detections dict.
        focal [B] float32, px of the network input: required by a camera-aware export,
        refused by a plain one (which could not use it)."""
        shape = tuple(np.shape(images))
        if len(shape) != 4 or shape[1:] != (*self.canvas, 3):
            raise ValueError(f"images must be [B, {self.canvas[0]}, {self.canvas[1]}, 3], "
                             f"got {list(shape)}")
        images = jnp.asarray(images, jnp.float32)
        if not self.camera_aware:
            if focal is not None:
                raise ValueError("this export is not camera-aware (its meta has no "
                                 "camera_aware): it takes no focal; call it with images only")
            return self._call(self.variables, images)
        if focal is None:
            raise ValueError("this export is camera-aware (model.camera_aware): call it with "
                             "focal [B] float32, each image's focal length in pixels of the "
                             "network input (calib focal x resize scale)")
        focal = np.asarray(focal, np.float32).reshape(-1)
        if focal.shape != (shape[0],) or not np.all(np.isfinite(focal) & (focal > 0)):
            raise ValueError(f"focal must be [{shape[0]}] positive pixels, one per image; got "
                             f"{focal.tolist()}")
        return self._call(self.variables, images, jnp.asarray(focal))


def load_exported(path: str | Path) -> ExportedInference:
    """Reads a file written by `export_inference` -> a callable (deserialize + `.call`)."""
    _require_flatbuffers()
    path = Path(path)
    with np.load(path, allow_pickle=False) as z:
        if "__exported__" not in z.files or "__meta__" not in z.files:
            raise ValueError(f"{path} is not a distinajax export (no __exported__/__meta__)")
        blob = bytearray(z["__exported__"].tobytes())
        meta = json.loads(z["__meta__"].tobytes().decode())
        flat = {tuple(k.split("/")): z[k] for k in z.files if not k.startswith("__")}
    fmt = meta.get("format")
    if fmt in OLD_FORMATS:
        raise ValueError(f"{path}: export format {fmt} (without NMS) is no longer read; "
                         "re-export it: python -m distinajax.convert export --workdir RUN "
                         f"--out {path.name}")
    if fmt != FORMAT:
        raise ValueError(f"{path}: unknown export format {fmt!r} (this version reads "
                         f"{FORMAT}); re-export it with this version")
    exported = jax.export.deserialize(blob)
    return ExportedInference(exported, traverse_util.unflatten_dict(flat), meta)
