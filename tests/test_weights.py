"""`model.backbone_weights=imagenet` and URLs: download, verify, cache, convert once, reuse.

A local HTTP server on 127.0.0.1 (a thread, stopped after each test) serves generated
checkpoints written as torch.save lays them out (`pth_files`); DISTINAJAX_WEIGHTS_URL points
the ImageNet file names at it and DISTINAJAX_WEIGHTS_DIR the cache at a temporary folder.
The published names carry the sha256 prefix of the published files, so each test names its
generated file by its own hash (as torchvision's names are made).
"""

from __future__ import annotations

import hashlib
import http.server
import socket
import threading
from pathlib import Path

import jax
import numpy as np
import pytest
from pth_files import write_pth

from distinajax import config as config_lib
from distinajax.commands import convert
from distinajax.interop import weights
from distinajax.interop.errors import WeightDownloadError, WeightFileError
from distinajax.interop.torch_import import load_state_dict, model_variables
from distinajax.runs.folder import init_variables_from


def resnet18_state_dict(rng) -> dict[str, np.ndarray]:
    """torchvision's resnet18().state_dict() keys and shapes, random values."""
    sd: dict[str, np.ndarray] = {}

    def bn(name: str, c: int) -> None:
        sd[f"{name}.weight"] = rng.uniform(0.5, 1.5, c).astype(np.float32)
        sd[f"{name}.bias"] = rng.normal(0, 0.1, c).astype(np.float32)
        sd[f"{name}.running_mean"] = rng.normal(0, 0.1, c).astype(np.float32)
        sd[f"{name}.running_var"] = rng.uniform(0.5, 1.5, c).astype(np.float32)
        sd[f"{name}.num_batches_tracked"] = np.asarray(0, np.int64)

    def conv(name: str, o: int, i: int, k: int) -> None:
        sd[name] = rng.normal(0, 0.05, (o, i, k, k)).astype(np.float32)

    conv("conv1.weight", 64, 3, 7)
    bn("bn1", 64)
    cin = 64
    for stage, planes in enumerate((64, 128, 256, 512), start=1):
        for b in range(2):
            p = f"layer{stage}.{b}."
            conv(p + "conv1.weight", planes, cin if b == 0 else planes, 3)
            bn(p + "bn1", planes)
            conv(p + "conv2.weight", planes, planes, 3)
            bn(p + "bn2", planes)
            if b == 0 and stage > 1:
                conv(p + "downsample.0.weight", planes, cin, 1)
                bn(p + "downsample.1", planes)
        cin = planes
    sd["fc.weight"] = rng.normal(0, 0.01, (1000, 512)).astype(np.float32)
    sd["fc.bias"] = np.zeros(1000, np.float32)
    return sd


class Files:
    """What the server serves: path -> (body, how), and every path requested."""

    def __init__(self) -> None:
        self.files: dict[str, tuple[bytes, str]] = {}
        self.requests: list[str] = []


@pytest.fixture
def server():
    files = Files()

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:  # noqa: N802 (http.server's name)
            files.requests.append(self.path)
            entry = files.files.get(self.path)
            if entry is None:
                self.send_error(404)
                return
            body, how = entry
            self.send_response(200)
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            if how == "truncated":  # promise the whole body, send half, hang up
                self.wfile.write(body[: len(body) // 2])
                self.close_connection = True
                return
            self.wfile.write(body)

        def log_message(self, *args) -> None:
            pass

    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    thread = threading.Thread(target=httpd.serve_forever, kwargs={"poll_interval": 0.05},
                              daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{httpd.server_address[1]}", files
    finally:
        httpd.shutdown()
        httpd.server_close()
        thread.join(timeout=5)


@pytest.fixture
def cache(tmp_path, monkeypatch) -> Path:
    d = tmp_path / "cache"
    monkeypatch.setenv(weights.ENV_DIR, str(d))
    return d


def publish(files: Files, base: str, monkeypatch, body: bytes, *, name: str | None = None,
            how: str = "ok", depth: int = 18) -> str:
    """Serves `body` as the ImageNet file for `depth`, named by its own sha256 prefix."""
    name = name or f"resnet{depth}-{hashlib.sha256(body).hexdigest()[:8]}.pth"
    monkeypatch.setitem(weights.IMAGENET_FILES, depth, name)
    monkeypatch.setenv(weights.ENV_BASE_URL, base + "/models/")
    files.files[f"/models/{name}"] = (body, how)
    return name


def small_pth(tmp_path, seed=0) -> bytes:
    sd = {"conv1.weight": np.random.default_rng(seed).normal(size=(4, 3, 7, 7)).astype(
        np.float32)}
    return write_pth(tmp_path / f"small{seed}.pth", sd).read_bytes()


def leftovers(cache: Path) -> list[str]:
    return sorted(p.name for p in cache.rglob("*") if p.is_file()) if cache.exists() else []


def closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def fill(abstract, rng):
    return jax.tree.map(lambda s: rng.uniform(0.5, 1.5, s.shape).astype(np.float32), abstract)


def test_imagenet_is_downloaded_verified_converted_once_and_reused(server, cache, tmp_path,
                                                                   monkeypatch):
    base, files = server
    sd = resnet18_state_dict(np.random.default_rng(0))
    body = write_pth(tmp_path / "r18.pth", sd).read_bytes()
    name = publish(files, base, monkeypatch, body)
    cfg = config_lib.Config(model=config_lib.ModelConfig(
        depth=18, norm="frozen", fpn_channels=16, head_channels=16, head_convs=1,
        num_classes=3, backbone_weights="imagenet"))
    tmpl = fill(model_variables(cfg, abstract=True), np.random.default_rng(1))
    logs: list[str] = []
    v1 = init_variables_from(cfg.model.backbone_weights, cfg, tmpl, log=logs.append)
    assert files.requests == [f"/models/{name}"]
    assert leftovers(cache) == [name, name + ".safetensors"]  # nothing half-written
    np.testing.assert_array_equal(v1["params"]["backbone"]["conv1"]["kernel"],
                                  sd["conv1.weight"].transpose(2, 3, 1, 0))
    np.testing.assert_array_equal(v1["batch_stats"]["backbone"]["layer4_1"]["bn2"]["var"],
                                  sd["layer4.1.bn2.running_var"])
    np.testing.assert_array_equal(v1["params"]["fpn"]["P6"]["kernel"],  # only the backbone
                                  tmpl["params"]["fpn"]["P6"]["kernel"])
    assert any("mode backbone" in line and "imagenet" in line for line in logs)
    # Again: no request; the converted file alone is read (even with the .pth gone).
    (cache / name).unlink()
    v2 = init_variables_from("imagenet", cfg, tmpl, log=None)
    assert len(files.requests) == 1
    np.testing.assert_array_equal(v2["params"]["backbone"]["layer3_0"]["conv1"]["kernel"],
                                  v1["params"]["backbone"]["layer3_0"]["conv1"]["kernel"])


def test_wrong_hash_is_refused_and_nothing_is_kept(server, cache, tmp_path, monkeypatch):
    base, files = server
    publish(files, base, monkeypatch, small_pth(tmp_path), name="resnet18-00000000.pth")
    with pytest.raises(WeightDownloadError) as e:
        weights.imagenet_weights(18)
    msg = str(e.value)
    assert "sha256" in msg and "00000000" in msg and base in msg and "\n" not in msg
    assert leftovers(cache) == []


def test_truncated_download_is_refused_and_nothing_is_kept(server, cache, tmp_path,
                                                           monkeypatch):
    base, files = server
    publish(files, base, monkeypatch, small_pth(tmp_path), how="truncated")
    with pytest.raises(WeightDownloadError, match="incomplete") as e:
        weights.imagenet_weights(18)
    assert "\n" not in str(e.value)
    assert leftovers(cache) == []


def test_no_network_names_url_cache_path_and_command(cache, monkeypatch):
    base = f"http://127.0.0.1:{closed_port()}/models"
    monkeypatch.setenv(weights.ENV_BASE_URL, base)
    with pytest.raises(WeightDownloadError) as e:
        weights.imagenet_weights(101)
    msg = str(e.value)
    url = f"{base}/resnet101-63fe2227.pth"
    assert url in msg and str(cache / "resnet101-63fe2227.pth") in msg
    assert "python -m distinajax.convert fetch-weights --depth 101 --file" in msg
    assert "\n" not in msg and leftovers(cache) == []
    # The same through the config path and the convert CLI (exit 2, one line).
    cfg = config_lib.Config(model=config_lib.ModelConfig(depth=101, norm="frozen"))
    with pytest.raises(WeightDownloadError, match="fetch-weights"):
        init_variables_from("imagenet", cfg, {}, log=None)
    assert convert.main(["fetch-weights", "--depth", "101"]) == 2


def test_manually_downloaded_file_is_placed_and_verified(server, cache, tmp_path, monkeypatch,
                                                         capsys):
    base, files = server
    body = small_pth(tmp_path)
    name = publish(files, base, monkeypatch, body)
    monkeypatch.setenv(weights.ENV_BASE_URL, f"http://127.0.0.1:{closed_port()}/")  # offline
    elsewhere = tmp_path / "downloads" / name
    elsewhere.parent.mkdir()
    elsewhere.write_bytes(body)
    assert convert.main(["fetch-weights", "--depth", "18", "--file", str(elsewhere)]) == 0
    assert leftovers(cache) == [name, name + ".safetensors"]
    path = weights.imagenet_weights(18)  # offline, from the cache
    np.testing.assert_array_equal(load_state_dict(path)["conv1.weight"],
                                  load_state_dict(elsewhere)["conv1.weight"])
    other = tmp_path / "other.pth"
    other.write_bytes(small_pth(tmp_path, seed=1))
    capsys.readouterr()
    assert convert.main(["fetch-weights", "--depth", "18", "--file", str(other)]) == 2
    assert "is not that of" in capsys.readouterr().err
    assert files.requests == []


def test_damaged_cache_entries(server, cache, tmp_path, monkeypatch):
    """A damaged converted file is made again from the .pth (no request); a .pth in the
    cache whose hash is wrong is refused, naming it."""
    base, files = server
    name = publish(files, base, monkeypatch, small_pth(tmp_path))
    conv = weights.imagenet_weights(18)
    conv.write_bytes(conv.read_bytes()[:20])
    logs: list[str] = []
    again = weights.imagenet_weights(18, log=logs.append)
    assert again == conv and len(files.requests) == 1
    assert any("damaged" in line for line in logs)
    assert set(load_state_dict(again)) == {"conv1.weight"}
    conv.unlink()
    (cache / name).write_bytes(small_pth(tmp_path, seed=2))
    with pytest.raises(WeightFileError, match=f"{name}: sha256"):
        weights.imagenet_weights(18)


def test_http_url_is_cached_by_url(server, cache, tmp_path):
    base, files = server
    files.files["/ckpt/w.pth"] = (small_pth(tmp_path), "ok")
    url = f"{base}/ckpt/w.pth"
    first = weights.resolve(url)
    assert weights.resolve(url) == first and files.requests == ["/ckpt/w.pth"]
    assert first.name == "w.pth.safetensors" and first.parent.name.startswith("url-")
    assert set(load_state_dict(first)) == {"conv1.weight"}
    with pytest.raises(WeightDownloadError, match="HTTP 404") as e:
        weights.resolve(f"{base}/ckpt/missing.pth")
    assert f"{base}/ckpt/missing.pth" in str(e.value)
    assert not any(n.startswith(".") for n in leftovers(cache))
