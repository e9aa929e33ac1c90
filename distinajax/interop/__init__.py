"""Interoperability: PyTorch weight import (no torch needed), published ImageNet weights by
name, and `jax.export` of the inference function. Run folders (writing converted weights as
one, initialising a run from any weight source) are `distinajax.runs.folder`'s."""

from distinajax.interop.errors import (
    MissingTorchError,
    WeightDownloadError,
    WeightFileError,
    WeightImportError,
)
from distinajax.interop.export import export_inference, load_exported
from distinajax.interop.pth import read_pth
from distinajax.interop.torch_import import (
    DISTANCE_HEAD_KEYS,
    ImportReport,
    convert_state_dict,
    infer_model_config,
    load_state_dict,
    variables_to_state_dict,
)

__all__ = [
    "DISTANCE_HEAD_KEYS",
    "ImportReport",
    "MissingTorchError",
    "WeightDownloadError",
    "WeightFileError",
    "WeightImportError",
    "convert_state_dict",
    "export_inference",
    "infer_model_config",
    "load_exported",
    "load_state_dict",
    "read_pth",
    "variables_to_state_dict",
]
