"""Interoperability: PyTorch weight import (no torch needed), published ImageNet weights by
name, and `jax.export` of the inference function."""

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
    init_variables_from,
    load_converted,
    load_state_dict,
    save_converted,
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
    "init_variables_from",
    "load_converted",
    "load_exported",
    "load_state_dict",
    "read_pth",
    "save_converted",
    "variables_to_state_dict",
]
