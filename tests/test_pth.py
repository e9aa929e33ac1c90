"""Reading `.pth` without torch: torch.save's layouts, a pickle that must not run, bad files.

The files are written by `pth_files` exactly as torch.save lays them out (see its
docstring), so these tests need no torch; `test_torch_import.test_against_torch_modules` reads a
real torch.save file where torch is installed.
"""

from __future__ import annotations

import pickle
import zipfile

import numpy as np
import pytest
from pth_files import (
    Call,
    Global,
    Storage,
    Tensor,
    pickle_bytes,
    tensors,
    write_legacy_pth,
    write_pth,
)
from safetensors.numpy import save_file

from distinajax.interop.errors import WeightFileError, WeightImportError
from distinajax.interop.pth import read_pth
from distinajax.interop.torch_import import load_state_dict


def _state_dict(rng) -> dict[str, np.ndarray]:
    return {
        "conv1.weight": rng.normal(size=(4, 3, 7, 7)).astype(np.float32),
        "bn1.weight": rng.uniform(0.5, 1.5, 4).astype(np.float32),
        "bn1.running_var": rng.uniform(0.5, 1.5, 4).astype(np.float64),
        "bn1.num_batches_tracked": np.asarray(7, np.int64),
        "fc.bias": rng.normal(size=(10,)).astype(np.float16),
        "mask": np.array([True, False, True]),
        "empty": np.zeros((0, 3), np.float32),
    }


@pytest.mark.parametrize("archive,byteorder", [("archive", "little"), ("resnet18-f37072fd",
                                                                       None), ("x", "big")])
def test_zip_format_round_trip(tmp_path, archive, byteorder):
    """Every dtype, 0-d and empty tensors; archive name and byte-order record as torch
    versions write them (no record before torch 2.1 means little-endian)."""
    sd = _state_dict(np.random.default_rng(0))
    path = write_pth(tmp_path / "w.pth", sd, archive=archive, byteorder=byteorder)
    back = read_pth(path)
    assert list(back) == list(sd)  # an OrderedDict, in order
    assert back._metadata == {"": {"version": 1}}  # state_dict()'s attribute, via BUILD
    for k, v in sd.items():
        assert back[k].dtype == v.dtype and back[k].shape == v.shape, k
        np.testing.assert_array_equal(back[k], v)
    flat = load_state_dict(path)  # floats become float32, the rest keeps its dtype
    assert flat["fc.bias"].dtype == np.float32 and flat["bn1.running_var"].dtype == np.float32
    assert flat["bn1.num_batches_tracked"].dtype == np.int64


def test_views_offsets_and_shared_storages(tmp_path):
    """size/stride/offset as torch records them: a transposed view and a strided slice of
    one storage, a parameter wrapping a tensor, nested checkpoint dicts."""
    st = Storage("0", np.arange(12, dtype=np.float32))
    base = np.arange(12, dtype=np.float32)
    obj = {
        "epoch": 3,
        "model_state_dict": {
            "t": Tensor(st, 0, (4, 3), (1, 4)),  # base.reshape(3, 4).T
            "v": Tensor(st, 2, (5,), (2,)),  # base[2::2]
            "p": Call(Global("torch._utils", "_rebuild_parameter"),
                      (Tensor(st, 1, (2, 2), (2, 1)), True, {})),
        },
        "optimizer_state_dict": {"state": {0: {"step": 5}},
                                 "param_groups": [{"lr": 0.1, "params": [0]}]},
    }
    data, _ = pickle_bytes(obj)
    path = tmp_path / "views.pth"
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("archive/data.pkl", data)
        zf.writestr("archive/data/0", base.tobytes())
    back = read_pth(path)
    np.testing.assert_array_equal(back["model_state_dict"]["t"], base.reshape(3, 4).T)
    np.testing.assert_array_equal(back["model_state_dict"]["v"], base[2::2])
    np.testing.assert_array_equal(back["model_state_dict"]["p"], base[1:5].reshape(2, 2))
    assert back["optimizer_state_dict"]["param_groups"][0]["lr"] == 0.1
    flat = load_state_dict(path)  # the wrapper found, epoch and optimizer ignored
    assert set(flat) == {"t", "v", "p"}


def test_legacy_format(tmp_path):
    sd = _state_dict(np.random.default_rng(1))
    path = write_legacy_pth(tmp_path / "old.pth", {"state_dict": sd})
    back = read_pth(path)["state_dict"]
    for k, v in sd.items():
        np.testing.assert_array_equal(back[k], v)
    # Cut inside the storages: refused, naming the file.
    raw = path.read_bytes()
    (tmp_path / "cut.pth").write_bytes(raw[:-20])
    with pytest.raises(WeightFileError, match="cut.pth.*ends inside storage"):
        read_pth(tmp_path / "cut.pth")


def _zip_with(tmp_path, name: str, obj) -> object:
    data, storages = pickle_bytes(tensors(obj))
    path = tmp_path / name
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("archive/data.pkl", data)
        for key, st in storages.items():
            zf.writestr(f"archive/data/{key}", st.data.tobytes())
    return path


@pytest.mark.parametrize("module,name", [("os", "system"), ("posix", "system"),
                                          ("builtins", "eval"), ("subprocess", "call")])
def test_code_in_a_pickle_is_refused_not_run(tmp_path, module, name):
    sentinel = tmp_path / "ran"
    payload = {"w": np.zeros(2, np.float32),
               "x": Call(Global(module, name), (f"touch {sentinel}",))}
    for path in (_zip_with(tmp_path, "evil.pth", payload),
                 write_legacy_pth(tmp_path / "evil_legacy.pth", payload)):
        with pytest.raises(WeightFileError) as e:
            load_state_dict(path)
        msg = str(e.value)
        assert str(path) in msg and f"{module}.{name}" in msg and "\n" not in msg
        assert not sentinel.exists()


def test_a_pickled_module_is_refused_with_what_to_do(tmp_path):
    """torch.save(model) pickles the model's class: refused, saying to save a state dict."""
    model = Call(Global("retinanet.model", "ResNet"), ())
    with pytest.raises(WeightFileError, match=r"retinanet\.model\.ResNet.*state_dict"):
        read_pth(_zip_with(tmp_path, "model.pth", model))
    # A global we allow, but called with something that is not a storage.
    odd = Call(Global("torch._utils", "_rebuild_tensor_v2"), ("nope", 0, (2,), (1,), False,
                                                              {}))
    with pytest.raises(WeightFileError, match="persistent storage"):
        read_pth(_zip_with(tmp_path, "odd.pth", {"w": odd}))


def test_views_outside_their_storage_are_refused(tmp_path):
    st = Storage("0", np.arange(6, dtype=np.float32))
    for i, (off, size, stride) in enumerate([(0, (7,), (1,)), (4, (2, 2), (1, 1)),
                                             (0, (3, 3), (3, 1))]):
        path = _zip_with(tmp_path, f"oob{i}.pth", {"w": Tensor(st, off, size, stride)})
        with pytest.raises(WeightFileError, match="reads past its storage"):
            read_pth(path)


def test_damaged_and_foreign_files_are_one_line_errors(tmp_path):
    good = write_pth(tmp_path / "good.pth", _state_dict(np.random.default_rng(2)))
    raw = good.read_bytes()
    cases = {
        "truncated.pth": raw[: len(raw) // 2],
        "empty.pth": b"",
        "text.pth": b"this is not a checkpoint\n" * 4,
        "plain_pickle.pt": pickle.dumps({"a": 1}, protocol=2),
        "jpeg.pth": b"\xff\xd8\xff\xe0" + bytes(64),
    }
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
    no_pkl = tmp_path / "no_pkl.pth"
    with zipfile.ZipFile(no_pkl, "w") as zf:
        zf.writestr("archive/other.txt", "x")
    data, _ = pickle_bytes(Tensor(Storage("0", np.zeros(4, np.float32)), 0, (4,), (1,)))
    missing = tmp_path / "no_storage.pth"
    with zipfile.ZipFile(missing, "w") as zf:
        zf.writestr("archive/data.pkl", data)
    short = tmp_path / "short_storage.pth"
    with zipfile.ZipFile(short, "w") as zf:
        zf.writestr("archive/data.pkl", data)
        zf.writestr("archive/data/0", bytes(8))
    for path in [*(tmp_path / n for n in cases), no_pkl, missing, short]:
        with pytest.raises(WeightFileError) as e:
            load_state_dict(path)
        assert str(path) in str(e.value) and "\n" not in str(e.value), path.name


def test_bad_npz_and_safetensors_files(tmp_path):
    arrays = {"conv1.weight": np.ones((2, 3, 1, 1), np.float32)}
    np.savez(tmp_path / "good.npz", **arrays)
    save_file(arrays, str(tmp_path / "good.safetensors"))
    cases: dict[str, bytes] = {
        "empty.npz": b"",
        "truncated.npz": (tmp_path / "good.npz").read_bytes()[:60],
        "garbage.npz": b"PK\x03\x04 not really",
        "empty.safetensors": b"",
        "garbage.safetensors": b"\x10\x00\x00\x00\x00\x00\x00\x00{not json}",
        "truncated.safetensors": (tmp_path / "good.safetensors").read_bytes()[:-5],
    }
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
    np.savez(tmp_path / "objects.npz", w=np.array([{"a": 1}], dtype=object))
    np.savez(tmp_path / "no_arrays.npz")
    save_file({}, str(tmp_path / "no_tensors.safetensors"))
    np.save(tmp_path / "single.npy", np.ones(3))
    (tmp_path / "single.npz").write_bytes((tmp_path / "single.npy").read_bytes())
    names = [*cases, "objects.npz", "no_arrays.npz", "no_tensors.safetensors", "single.npz"]
    for name in names:
        with pytest.raises(WeightFileError) as e:
            load_state_dict(tmp_path / name)
        assert str(tmp_path / name) in str(e.value) and "\n" not in str(e.value), name
    with pytest.raises(WeightFileError, match="unknown weights format"):
        (tmp_path / "w.h5").write_bytes(b"")
        load_state_dict(tmp_path / "w.h5")
    assert issubclass(WeightFileError, WeightImportError)
    assert set(load_state_dict(tmp_path / "good.npz")) == set(arrays)
