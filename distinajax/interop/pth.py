"""Read PyTorch `.pth` checkpoints without PyTorch, and without letting a file run code.

`torch.save` (torch >= 1.6) writes a zip archive:

    <archive>/data.pkl     a protocol-2 pickle of the object; each tensor is reduced to
                           torch._utils._rebuild_tensor_v2(storage, offset, size, stride,
                           requires_grad, backward_hooks[, metadata]) and each storage is a
                           persistent id ('storage', torch.FloatStorage, key, location, numel)
    <archive>/data/<key>   the storage's raw bytes (numel elements)
    <archive>/byteorder    'little' or 'big' (absent before torch 2.1: little)
    <archive>/version ...  format records, not needed here

Older torch wrote the legacy format instead: one stream of pickles (magic number, protocol
1001, a system-info dict, the object with persistent ids ('storage', type, key, location,
numel, view), the list of storage keys), then each storage as an int64 element count and
its bytes. Both are read here.

The unpickler resolves only an allow-list of globals, each to a function or marker of its
own (no module is ever imported): the tensor and parameter rebuilds, the storage classes
and `collections.OrderedDict`. Anything else (a pickled `nn.Module`, `os.system`, ...) is
refused, naming the file and the global, before it could be called. Tensors become numpy
arrays, built from the storage bytes with the recorded dtype, offset, size and stride
(bounds-checked against the storage).
"""

from __future__ import annotations

import collections
import dataclasses
import io
import pickle
import struct
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import ml_dtypes
import numpy as np

from distinajax.interop.errors import WeightFileError

# torch storage class -> numpy dtype (native sizes; the byte order is applied per file).
STORAGE_DTYPES: dict[str, np.dtype] = {
    "FloatStorage": np.dtype(np.float32),
    "DoubleStorage": np.dtype(np.float64),
    "HalfStorage": np.dtype(np.float16),
    "BFloat16Storage": np.dtype(ml_dtypes.bfloat16),
    "LongStorage": np.dtype(np.int64),
    "IntStorage": np.dtype(np.int32),
    "ShortStorage": np.dtype(np.int16),
    "CharStorage": np.dtype(np.int8),
    "ByteStorage": np.dtype(np.uint8),
    "BoolStorage": np.dtype(np.bool_),
    "UntypedStorage": np.dtype(np.uint8),
}
LEGACY_MAGIC = 0x1950A86A20F9469CFC6C
LEGACY_PROTOCOL = 1001
_REFUSED_HINT = ("a weights file may hold only tensors and plain containers; if it is a whole "
                 "pickled model (torch.save(model)), load it once where you trust it and save "
                 "model.state_dict() instead")


@dataclasses.dataclass(frozen=True, slots=True)
class StorageType:
    """What a `torch.<X>Storage` global resolves to: its name and numpy dtype. Frozen with
    slots, so a pickle's BUILD cannot change it."""

    name: str
    dtype: np.dtype


@dataclasses.dataclass
class _Storage:
    """One storage: its element type, length, and (once read) its bytes as a flat array.

    `base` and `offset` describe a legacy view into another storage (elements)."""

    key: str
    dtype: np.dtype
    numel: int
    array: np.ndarray | None = None
    base: _Storage | None = None
    offset: int = 0

    def flat(self) -> np.ndarray:
        if self.base is not None:
            return self.base.flat()[self.offset:self.offset + self.numel]
        if self.array is None:
            raise ValueError(f"storage {self.key!r} has no data in the file")
        return self.array


@dataclasses.dataclass
class _TensorRef:
    """A tensor as the pickle describes it; made an array once all storages are read."""

    storage: _Storage
    offset: int
    size: tuple[int, ...]
    stride: tuple[int, ...]


class RefusedGlobal(pickle.UnpicklingError):
    """The pickle names a global outside the allow-list."""

    def __init__(self, module: str, name: str):
        self.qualname = f"{module}.{name}"
        super().__init__(f"refused to unpickle the global {self.qualname}")


def _ints(value: Any, what: str) -> tuple[int, ...]:
    if not isinstance(value, tuple | list) or not all(
            isinstance(v, int) and not isinstance(v, bool) for v in value):
        raise ValueError(f"tensor {what} must be a tuple of ints, got {value!r:.60}")
    return tuple(value)


def _rebuild_tensor(storage: Any, storage_offset: Any, size: Any, stride: Any,
                    *_ignored: Any) -> _TensorRef:
    """torch._utils._rebuild_tensor(_v2): (storage, offset, size, stride, requires_grad,
    backward_hooks[, metadata]); gradients and hooks mean nothing here."""
    if not isinstance(storage, _Storage):
        raise ValueError(f"a tensor's storage must be a persistent storage id, got "
                         f"{type(storage).__name__}")
    if not isinstance(storage_offset, int) or storage_offset < 0:
        raise ValueError(f"bad tensor storage offset {storage_offset!r:.40}")
    size, stride = _ints(size, "size"), _ints(stride, "stride")
    if len(size) != len(stride) or any(s < 0 for s in size) or any(s < 0 for s in stride):
        raise ValueError(f"bad tensor size {size} / stride {stride}")
    if all(size):  # an empty tensor reads nothing
        last = storage_offset + sum((n - 1) * s for n, s in zip(size, stride, strict=True))
        if last >= storage.numel:
            raise ValueError(f"tensor of size {list(size)}, stride {list(stride)} at offset "
                             f"{storage_offset} reads past its storage of {storage.numel}")
    return _TensorRef(storage, storage_offset, size, stride)


def _rebuild_parameter(data: Any, *_ignored: Any) -> Any:
    """torch._utils._rebuild_parameter(data, requires_grad, backward_hooks[, state])."""
    if not isinstance(data, _TensorRef):
        raise ValueError("a parameter must wrap a tensor")
    return data


class _Call:
    """A fresh wrapper per lookup: no __dict__ and no __setstate__, so a pickle's BUILD can
    neither decorate our functions nor leave state behind for the next file."""

    __slots__ = ("fn",)

    def __init__(self, fn: Callable[..., Any]):
        self.fn = fn

    def __call__(self, *args: Any) -> Any:
        return self.fn(*args)


# module.name in the pickle -> a factory of what it resolves to (fresh for every lookup).
_ALLOWED: dict[str, Callable[[], Any]] = {
    "collections.OrderedDict": lambda: collections.OrderedDict,
    "torch._utils._rebuild_tensor": lambda: _Call(_rebuild_tensor),
    "torch._utils._rebuild_tensor_v2": lambda: _Call(_rebuild_tensor),
    "torch._utils._rebuild_parameter": lambda: _Call(_rebuild_parameter),
    "torch._utils._rebuild_parameter_with_state": lambda: _Call(_rebuild_parameter),
    **{f"torch.{name}": (lambda n=name, d=dtype: StorageType(n, d))
       for name, dtype in STORAGE_DTYPES.items()},
}


class _Unpickler(pickle.Unpickler):
    """Resolves only `_ALLOWED` (never importing anything); persistent ids go to
    `load_storage`."""

    def __init__(self, file: io.BytesIO, load_storage: Callable[[Any], _Storage] | None):
        super().__init__(file, encoding="utf-8")
        self._load_storage = load_storage

    def find_class(self, module: str, name: str) -> Any:
        make = _ALLOWED.get(f"{module}.{name}")
        if make is None:
            raise RefusedGlobal(module, name)
        return make()

    def persistent_load(self, pid: Any) -> Any:
        if self._load_storage is None:
            raise pickle.UnpicklingError("unexpected persistent id")
        return self._load_storage(pid)


def _storage_id(pid: Any, legacy: bool) -> tuple[StorageType, str, int, Any]:
    """Checks a persistent id -> (storage type, key, numel, legacy view or None)."""
    n = 6 if legacy else 5
    if not (isinstance(pid, tuple) and len(pid) == n and pid[0] == "storage"):
        raise ValueError(f"unexpected persistent id {pid!r:.80}")
    stype, key, _location, numel = pid[1:5]
    if not isinstance(stype, StorageType):
        raise ValueError(f"persistent id names no storage class: {stype!r:.60}")
    if not isinstance(key, str) or not key or "/" in key or key.startswith("."):
        raise ValueError(f"bad storage key {key!r:.40}")
    if not isinstance(numel, int) or numel < 0:
        raise ValueError(f"bad storage size {numel!r:.40}")
    return stype, key, numel, pid[5] if legacy else None


def _resolve(obj: Any, seen: dict[int, Any]) -> Any:
    """Replaces every `_TensorRef` in dicts, lists and tuples by its numpy array."""
    if isinstance(obj, _TensorRef):
        base = obj.storage.flat()
        item = base.dtype.itemsize
        if not all(obj.size):
            arr = np.empty(obj.size, base.dtype)
        else:
            arr = np.lib.stride_tricks.as_strided(
                base[obj.offset:], shape=obj.size, strides=[s * item for s in obj.stride],
                writeable=False)
        return np.array(arr, dtype=base.dtype.newbyteorder("="), copy=True)
    if id(obj) in seen:
        return seen[id(obj)]
    if isinstance(obj, dict):
        seen[id(obj)] = obj
        for k in list(obj):
            obj[k] = _resolve(obj[k], seen)
        return obj
    if isinstance(obj, list):
        seen[id(obj)] = obj
        obj[:] = [_resolve(v, seen) for v in obj]
        return obj
    if isinstance(obj, tuple):
        out = tuple(_resolve(v, seen) for v in obj)
        seen[id(obj)] = out
        return out
    return obj


def _read_zip(raw: bytes) -> Any:
    with zipfile.ZipFile(io.BytesIO(raw)) as zf:
        names = zf.namelist()
        pkls = [n for n in names if n == "data.pkl"
                or (n.endswith("/data.pkl") and n.count("/") == 1)]
        if len(pkls) != 1:
            raise ValueError("a zip without one <archive>/data.pkl: not a torch.save "
                             "checkpoint")
        prefix = pkls[0][: -len("data.pkl")]
        order = "<"
        if prefix + "byteorder" in names:
            word = zf.read(prefix + "byteorder").decode("ascii", "replace").strip()
            if word not in ("little", "big"):
                raise ValueError(f"unknown byteorder record {word!r:.20}")
            order = "<" if word == "little" else ">"
        storages: dict[str, _Storage] = {}

        def load_storage(pid: Any) -> _Storage:
            stype, key, numel, _ = _storage_id(pid, legacy=False)
            if key in storages:
                return storages[key]
            member = f"{prefix}data/{key}"
            if member not in names:
                raise ValueError(f"storage {key!r} is missing from the archive")
            data = zf.read(member)
            dtype = stype.dtype.newbyteorder(order) if stype.dtype.itemsize > 1 else stype.dtype
            if len(data) < numel * dtype.itemsize:
                raise ValueError(f"storage {key!r} holds {len(data)} bytes, needs "
                                 f"{numel * dtype.itemsize}")
            st = _Storage(key, dtype, numel, np.frombuffer(data, dtype, count=numel))
            storages[key] = st
            return st

        obj = _Unpickler(io.BytesIO(zf.read(pkls[0])), load_storage).load()
    return _resolve(obj, {})


def _read_legacy(raw: bytes) -> Any:
    f = io.BytesIO(raw)
    plain = lambda: _Unpickler(f, None).load()  # noqa: E731  (no globals, no storages)
    if plain() != LEGACY_MAGIC:
        raise ValueError("not a torch checkpoint (no torch magic number)")
    if plain() != LEGACY_PROTOCOL:
        raise ValueError("unknown legacy torch protocol version")
    info = plain()
    little = info.get("little_endian", True) if isinstance(info, dict) else True
    order = "<" if little else ">"
    roots: dict[str, _Storage] = {}
    views: dict[str, _Storage] = {}

    def load_storage(pid: Any) -> _Storage:
        stype, key, numel, view = _storage_id(pid, legacy=True)
        dtype = stype.dtype.newbyteorder(order) if stype.dtype.itemsize > 1 else stype.dtype
        root = roots.setdefault(key, _Storage(key, dtype, numel))
        if root.dtype != dtype or root.numel != numel:
            raise ValueError(f"storage {key!r} is described twice, differently")
        if view is None:
            return root
        if not (isinstance(view, tuple) and len(view) == 3):
            raise ValueError(f"bad storage view {view!r:.60}")
        vkey, voff, vsize = view
        if not (isinstance(voff, int) and isinstance(vsize, int) and voff >= 0
                and vsize >= 0 and voff + vsize <= numel):
            raise ValueError(f"storage view {view!r:.60} lies outside its storage")
        return views.setdefault(str(vkey), _Storage(str(vkey), dtype, vsize, base=root,
                                                    offset=voff))

    obj = _Unpickler(f, load_storage).load()
    keys = plain()
    if not isinstance(keys, list) or not all(isinstance(k, str) for k in keys):
        raise ValueError("the storage key list is malformed")
    for key in keys:
        st = roots.get(key)
        if st is None:
            raise ValueError(f"data for storage {key!r}, which no tensor uses")
        head = f.read(8)
        if len(head) != 8:
            raise ValueError(f"the file ends before storage {key!r}")
        (numel,) = struct.unpack(order + "q", head)
        nbytes = numel * st.dtype.itemsize
        if numel != st.numel:
            raise ValueError(f"storage {key!r} has {numel} elements, its id says {st.numel}")
        data = f.read(nbytes)
        if len(data) != nbytes:
            raise ValueError(f"the file ends inside storage {key!r}")
        st.array = np.frombuffer(data, st.dtype, count=numel)
    return _resolve(obj, {})


def read_pth(path: str | Path) -> Any:
    """Reads a `torch.save` file (zip or legacy) -> the saved object, tensors as numpy.

    Raises `WeightFileError` (one line, naming the file) for a refused global, a damaged or
    truncated file, or a file of another kind.
    """
    path = Path(path)
    raw = path.read_bytes()
    if raw[:4] == b"PK\x03\x04":
        reader = _read_zip
    elif raw[:2] == b"\x80\x02":
        reader = _read_legacy
    elif raw[257:262] == b"ustar":
        raise WeightFileError(path, "a tar-format checkpoint (torch < 0.4), not read here: "
                                    "re-save it with a current torch")
    else:
        what = "empty" if not raw else "neither a torch.save zip nor a legacy torch pickle"
        raise WeightFileError(path, f"not a PyTorch checkpoint ({what}); download or copy "
                                    "it again")
    try:
        return reader(raw)
    except RefusedGlobal as e:
        raise WeightFileError(path, f"refused to unpickle the global {e.qualname}: "
                                    f"{_REFUSED_HINT}") from None
    except zipfile.BadZipFile as e:
        raise WeightFileError(path, f"damaged or truncated zip ({e}); download or copy it "
                                    "again") from None
    except (pickle.UnpicklingError, ValueError, TypeError, KeyError, IndexError,
            AttributeError, EOFError, RecursionError, struct.error, UnicodeDecodeError) as e:
        raise WeightFileError(path, f"cannot be read as a PyTorch checkpoint ({e}); download "
                                    "or copy it again") from None
