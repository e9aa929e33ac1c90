"""Writes `.pth` files as `torch.save` lays them out, without torch (test helper).

Zip format (torch >= 1.6): `archive/data.pkl` is a protocol-2 pickle in which a tensor is
`torch._utils._rebuild_tensor_v2(storage, offset, size, stride, requires_grad,
OrderedDict())` and a storage the persistent id `('storage', torch.FloatStorage, key, 'cpu',
numel)`; `archive/data/<key>` holds its bytes, `archive/byteorder` the byte order,
`archive/version` the format version. The legacy format is a stream of pickles (magic,
protocol 1001, system info, the object, the storage keys) followed by each storage as an
int64 count and its bytes. A state dict is an OrderedDict with a `_metadata` attribute, as
`nn.Module.state_dict()` returns it. Globals are written by name (`Global`), so nothing of
torch needs to exist.
"""

from __future__ import annotations

import collections
import dataclasses
import io
import pickle
import struct
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

STORAGE_NAMES = {
    np.dtype(np.float32): "FloatStorage", np.dtype(np.float64): "DoubleStorage",
    np.dtype(np.float16): "HalfStorage", np.dtype(np.int64): "LongStorage",
    np.dtype(np.int32): "IntStorage", np.dtype(np.int16): "ShortStorage",
    np.dtype(np.int8): "CharStorage", np.dtype(np.uint8): "ByteStorage",
    np.dtype(np.bool_): "BoolStorage",
}
LEGACY_MAGIC = 0x1950A86A20F9469CFC6C


@dataclasses.dataclass(frozen=True)
class Global:
    """`module.name`, written as a pickle GLOBAL opcode without importing anything."""

    module: str
    name: str

    def __call__(self, *args):  # pickle's save_reduce wants a callable; never called here
        raise TypeError(f"{self.module}.{self.name} is only a name")


@dataclasses.dataclass
class Storage:
    key: str
    data: np.ndarray  # 1-D, the storage's elements


@dataclasses.dataclass
class Tensor:
    """A tensor view: `size`/`stride` in elements into `storage` from `offset`."""

    storage: Storage
    offset: int
    size: tuple[int, ...]
    stride: tuple[int, ...]
    rebuild: Global = Global("torch._utils", "_rebuild_tensor_v2")

    def __reduce__(self):
        return (self.rebuild, (self.storage, self.offset, self.size, self.stride, False,
                               collections.OrderedDict()))


@dataclasses.dataclass
class Call:
    """Any `func(*args)` reduce, e.g. `Call(Global('os', 'system'), ('touch x',))`."""

    func: Global
    args: tuple

    def __reduce__(self):
        return (self.func, self.args)


class _Pickler(pickle._Pickler):  # the pure-Python pickler: its dispatch table is open
    dispatch = pickle._Pickler.dispatch.copy()

    def __init__(self, file, legacy: bool):
        super().__init__(file, protocol=2)
        self.legacy = legacy
        self.storages: dict[str, Storage] = {}

    def save_global_ref(self, obj: Global) -> None:
        self.write(pickle.GLOBAL + f"{obj.module}\n{obj.name}\n".encode())
        self.memoize(obj)

    dispatch[Global] = save_global_ref

    def persistent_id(self, obj: Any):
        if not isinstance(obj, Storage):
            return None
        self.storages[obj.key] = obj
        pid = ("storage", Global("torch", STORAGE_NAMES[obj.data.dtype]), obj.key, "cpu",
               int(obj.data.size))
        return pid + (None,) if self.legacy else pid


def tensors(obj: Any, counter: list[int] | None = None) -> Any:
    """numpy arrays in `obj` (dicts, lists, tuples) -> contiguous `Tensor`s, one storage
    each; a dict of arrays becomes a state-dict OrderedDict with `_metadata`."""
    counter = [0] if counter is None else counter
    if isinstance(obj, np.ndarray):
        c = obj.copy(order="C")  # (np.ascontiguousarray would make a 0-d array 1-d)
        st = Storage(str(counter[0]), c.reshape(-1))
        counter[0] += 1
        stride = tuple(s // c.itemsize for s in c.strides)
        return Tensor(st, 0, tuple(obj.shape), stride)
    if isinstance(obj, dict):
        out = collections.OrderedDict((k, tensors(v, counter)) for k, v in obj.items())
        if obj and all(isinstance(v, np.ndarray) for v in obj.values()):
            out._metadata = collections.OrderedDict({"": {"version": 1}})
        return out
    if isinstance(obj, list | tuple):
        return type(obj)(tensors(v, counter) for v in obj)
    return obj


def pickle_bytes(obj: Any, legacy: bool = False) -> tuple[bytes, dict[str, Storage]]:
    buf = io.BytesIO()
    p = _Pickler(buf, legacy)
    p.dump(obj)
    return buf.getvalue(), p.storages


def write_pth(path: str | Path, obj: Any, *, archive: str = "archive",
              byteorder: str | None = "little") -> Path:
    """torch.save's zip layout. `obj` may hold numpy arrays (converted) or `Tensor`s."""
    data, storages = pickle_bytes(tensors(obj))
    path = Path(path)
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as zf:
        zf.writestr(f"{archive}/data.pkl", data)
        if byteorder is not None:
            zf.writestr(f"{archive}/byteorder", byteorder)
        for key in sorted(storages):
            arr = storages[key].data
            if byteorder == "big":
                arr = arr.astype(arr.dtype.newbyteorder(">"))
            zf.writestr(f"{archive}/data/{key}", arr.tobytes())
        zf.writestr(f"{archive}/version", "3\n")
    return path


def write_legacy_pth(path: str | Path, obj: Any) -> Path:
    """torch's pre-1.6 format: pickles, then each storage as int64 count + bytes."""
    buf = io.BytesIO()
    for head in (LEGACY_MAGIC, 1001, {"protocol_version": 1001, "little_endian": True,
                                      "type_sizes": {"short": 2, "int": 4, "long": 4}}):
        pickle.dump(head, buf, protocol=2)
    data, storages = pickle_bytes(tensors(obj), legacy=True)
    buf.write(data)
    keys = sorted(storages)
    pickle.dump(keys, buf, protocol=2)
    for key in keys:
        arr = storages[key].data
        buf.write(struct.pack("<q", arr.size) + arr.astype(arr.dtype.newbyteorder("<")).tobytes())
    path = Path(path)
    path.write_bytes(buf.getvalue())
    return path
