"""Interoperability: PyTorch weight import and `jax.export` of the inference function."""

from distinajax.interop.export import export_inference, load_exported
from distinajax.interop.torch_import import (
    DISTANCE_HEAD_KEYS,
    ImportReport,
    MissingTorchError,
    WeightImportError,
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
    "WeightImportError",
    "convert_state_dict",
    "export_inference",
    "infer_model_config",
    "init_variables_from",
    "load_converted",
    "load_exported",
    "load_state_dict",
    "save_converted",
    "variables_to_state_dict",
]
