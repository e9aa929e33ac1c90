"""Weight files -> flat {torch key: numpy array}: .safetensors, .npz and .pth/.pt (through
the restricted unpickler of `interop.pth`); every bad file is one WeightFileError line."""

from __future__ import annotations

import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from distinajax.interop.errors import (
    WeightFileError,
    WeightImportError,
)

TORCH_SUFFIXES = (".pth", ".pt", ".bin", ".ckpt", ".tar")


def _to_numpy(value: Any) -> np.ndarray:
    """A tensor or array -> numpy; floating point always float32 (fp16/bf16 checkpoints)."""
    if hasattr(value, "detach"):  # a torch.Tensor: no torch import needed to recognise it
        value = value.detach().cpu()
        if value.is_floating_point():
            value = value.float()
        value = value.numpy()
    arr = np.asarray(value)
    if arr.dtype.kind == "f" or arr.dtype.name == "bfloat16":
        arr = arr.astype(np.float32)
    return arr


def _is_array(value: Any) -> bool:
    return hasattr(value, "shape") and hasattr(value, "dtype")


def unwrap_state_dict(obj: Any) -> dict[str, Any]:
    """Finds the flat `{name: tensor}` mapping inside a loaded checkpoint (dict wrappers)."""
    if isinstance(obj, Mapping) and not obj:
        raise ValueError("holds no arrays (an empty state dict)")
    for _ in range(3):  # wrappers nest at most a couple of levels in practice
        if not isinstance(obj, Mapping):
            break
        if obj and all(_is_array(v) for v in obj.values()):
            return dict(obj)
        inner = next((obj[k] for k in ("model_state_dict", "state_dict", "model")
                      if isinstance(obj.get(k), Mapping)), None)
        if inner is None:
            break
        obj = inner
    if isinstance(obj, Mapping):
        bad = [k for k, v in obj.items() if not _is_array(v)]
        raise WeightImportError(
            [], bad, [], hints=[
                "expected a flat {name: tensor} state dict, or a dict holding one under "
                "'model_state_dict', 'state_dict' or 'model'; these entries are not tensors"])
    raise TypeError(
        f"expected a state dict (a mapping of names to tensors), got {type(obj).__name__}; "
        "if this is a whole pickled nn.Module (torch.save(model)), load it where you trust "
        "the file and save model.state_dict() instead")


def _strip_prefixes(key: str) -> str:
    changed = True
    while changed:
        changed = False
        for p in ("module.", "_orig_mod."):
            if key.startswith(p):
                key, changed = key[len(p):], True
    return key


def _read_safetensors(path: Path) -> dict[str, np.ndarray]:
    from safetensors import SafetensorError
    from safetensors.numpy import load_file

    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError, TypeError) as e:
        raise WeightFileError(path, f"not a readable safetensors file ({e}); write it again "
                                    "(safetensors.numpy.save_file) or copy it again") from None


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    try:
        z = np.load(path, allow_pickle=False)  # no pickles: data only
        if not isinstance(z, np.lib.npyio.NpzFile):
            raise ValueError("a single .npy array, not an .npz archive of named arrays")
        with z:
            return {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as e:
        what = ("holds pickled objects, not plain arrays" if "allow_pickle" in str(e)
                else f"not a readable .npz archive ({e})")
        raise WeightFileError(path, f"{what}; write it again with numpy.savez") from None


def load_state_dict(path: str | Path) -> dict[str, np.ndarray]:
    """Reads `.safetensors`, `.npz` or `.pth`/`.pt` -> flat {torch name: array} (floats as
    float32, integer arrays kept as they are, for the checks in `convert_state_dict`).

    Wrappers (`model_state_dict`, `state_dict`, `model`) are unwrapped and `module.` /
    `_orig_mod.` prefixes stripped; the names are otherwise the file's own. A file that
    cannot be read as weights (damaged, truncated, empty, another format, a pickle of more
    than tensors) raises `WeightFileError`, one line naming it.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"weights file {path} not found" + (
            " (a folder, but not one written by distinajax.convert or train.py)"
            if path.is_dir() else ""))
    suffix = path.suffix.lower()
    if suffix == ".safetensors":
        raw: Any = _read_safetensors(path)
    elif suffix == ".npz":
        raw = _read_npz(path)
    elif suffix in TORCH_SUFFIXES:
        from distinajax.interop.pth import read_pth

        raw = read_pth(path)
    else:
        raise WeightFileError(path, f"unknown weights format {suffix!r}; use .safetensors, "
                                    f".npz or one of {list(TORCH_SUFFIXES)}")
    try:
        flat = unwrap_state_dict(raw)
    except WeightImportError as e:
        raise WeightFileError(path, "holds entries that are not tensors: "
                                    f"{', '.join(map(str, e.unexpected[:5]))}; "
                                    f"{e.hints[0] if e.hints else ''}") from None
    except (TypeError, ValueError) as e:
        raise WeightFileError(path, str(e)) from None
    out: dict[str, np.ndarray] = {}
    for k, v in flat.items():
        k2 = _strip_prefixes(str(k))
        if k2 in out:
            raise WeightImportError([], [k], [], source=str(path),
                                    hints=[f"{k!r} and another key both mean {k2!r}"])
        out[k2] = _to_numpy(v)
    return out


def normalize_state_dict(
    state_dict: Mapping[str, Any],
) -> tuple[dict[str, np.ndarray], list[tuple[str, str]]]:
    """-> (canonical dict, skipped). Canonical: no wrapper/`module.`; backbone at the top
    level (a `backbone.` prefix removed); `num_batches_tracked` and the ImageNet classifier
    `fc.*` set aside as (key, reason)."""
    flat = unwrap_state_dict(state_dict)
    out: dict[str, np.ndarray] = {}
    skipped: list[tuple[str, str]] = []
    for key, value in flat.items():
        k = _strip_prefixes(str(key))
        if k.endswith("num_batches_tracked"):
            skipped.append((k, "BatchNorm step counter (unused)"))
            continue
        if k.startswith("backbone."):
            k = k[len("backbone."):]
        if k.startswith("fc."):
            skipped.append((str(key), "ImageNet classifier (no counterpart in a detector)"))
            continue
        if k in out:
            raise WeightImportError([], [str(key)], [], hints=[
                f"{key!r} duplicates {k!r} (backbone keys both at the top level and under "
                "'backbone.')"])
        out[k] = _to_numpy(value)
    return out, skipped


# --------------------------------------------------------------------------- name mapping


