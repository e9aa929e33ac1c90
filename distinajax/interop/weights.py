"""Weights by name or URL: download once, verify, cache, convert once, reuse.

`model.backbone_weights=imagenet` means torchvision's published ImageNet weights
(`ResNet<depth>_Weights.IMAGENET1K_V1`, what the DistinaNet reference used) for the
configured depth. The file is fetched from torchvision's URL, its sha256 checked against the
prefix in its name (torch.hub's convention: `resnet101-63fe2227.pth` has a sha256 starting
`63fe2227`), stored in the cache, read once with the restricted unpickler (`interop.pth`,
no torch) and saved beside it as `<name>.safetensors` (torch names, float32, the source's
sha256 in its metadata); later runs read only that. http(s) URLs are cached the same way
(under `url-<hash of the URL>/`, verified when the name carries a hash prefix); `file://`
URLs are local paths.

Environment:
    DISTINAJAX_WEIGHTS_DIR  the cache folder (default $XDG_CACHE_HOME/distinajax/weights,
                            i.e. ~/.cache/distinajax/weights)
    DISTINAJAX_WEIGHTS_URL  the base URL of the ImageNet files (default torchvision's
                            https://download.pytorch.org/models/), e.g. a mirror

A download goes to a temporary file in the cache folder and is renamed into place only
after its length and hash check out, so the cache never holds a half-written or unverified
file. Without a network the error says where to put a file downloaded elsewhere, or
`python -m distinajax.convert fetch-weights --depth D --file FILE` does it (verified).
"""

from __future__ import annotations

import contextlib
import hashlib
import http.client
import os
import re
import shutil
import tempfile
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Callable
from pathlib import Path

from distinajax.interop.errors import WeightDownloadError, WeightFileError

IMAGENET = "imagenet"
# torchvision/models/resnet.py, ResNet{18,34,50,101,152}_Weights.IMAGENET1K_V1.
IMAGENET_FILES: dict[int, str] = {
    18: "resnet18-f37072fd.pth",
    34: "resnet34-b627a593.pth",
    50: "resnet50-0676ba61.pth",
    101: "resnet101-63fe2227.pth",
    152: "resnet152-394f9c45.pth",
}
DEFAULT_BASE_URL = "https://download.pytorch.org/models/"
ENV_DIR = "DISTINAJAX_WEIGHTS_DIR"
ENV_BASE_URL = "DISTINAJAX_WEIGHTS_URL"
CONVERTED_FORMAT = "distinajax.torch_state_dict/1"
CONVERTED_SUFFIX = ".safetensors"
TIMEOUT_S = 30.0  # per socket operation (connect, each read), not the whole download
_CHUNK = 1 << 20
_HASH_IN_NAME = re.compile(r"-([0-9a-f]{6,64})\.[A-Za-z0-9]+$")  # torch.hub's HASH_REGEX
# What a failing connection raises: refused, reset, timed out, HTTP errors, bad responses.
_NET_ERRORS = (urllib.error.URLError, http.client.HTTPException, OSError, ValueError)

Log = Callable[[str], None]


def _quiet(_: str) -> None:
    pass


def cache_dir() -> Path:
    """The weights cache: $DISTINAJAX_WEIGHTS_DIR, else ~/.cache/distinajax/weights."""
    env = os.environ.get(ENV_DIR)
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base).expanduser() / "distinajax" / "weights"


def imagenet_file(depth: int) -> str:
    if depth not in IMAGENET_FILES:
        raise WeightFileError(IMAGENET, f"no published ImageNet weights for ResNet-{depth}; "
                                        f"depths with weights: {sorted(IMAGENET_FILES)}")
    return IMAGENET_FILES[depth]


def imagenet_url(depth: int) -> str:
    base = os.environ.get(ENV_BASE_URL) or DEFAULT_BASE_URL
    return base.rstrip("/") + "/" + imagenet_file(depth)


def hash_prefix(filename: str) -> str | None:
    """The sha256 prefix a file name carries (`resnet18-f37072fd.pth` -> `f37072fd`)."""
    hit = _HASH_IN_NAME.search(filename)
    return hit[1] if hit else None


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def converted_path(path: Path) -> Path:
    return path.with_name(path.name + CONVERTED_SUFFIX)


def is_remote(spec: str) -> bool:
    """Whether `spec` is something this module resolves (not a plain local path)."""
    return spec.strip().lower() == IMAGENET or spec.startswith(("http://", "https://",
                                                                  "file://"))


def resolve(spec: str, depth: int | None = None, *, log: Log | None = None) -> Path:
    """`imagenet` (needs `depth`), an http(s) URL, a `file://` URL or a path -> a local
    weights file (for the first two: the cached converted `.safetensors`)."""
    log = log or _quiet
    spec = spec.strip()
    if spec.lower() == IMAGENET:
        if depth is None:
            raise WeightFileError(IMAGENET, "needs a ResNet depth (model.depth)")
        return imagenet_weights(depth, log=log)
    if spec.startswith("file://"):
        parsed = urllib.parse.urlparse(spec)
        if parsed.netloc not in ("", "localhost"):
            raise WeightFileError(spec, "a file:// URL of another host; use a local path")
        return Path(urllib.request.url2pathname(parsed.path))
    if spec.startswith(("http://", "https://")):
        return url_weights(spec, log=log)
    return Path(spec).expanduser()


def _place_hint(url: str, dest: Path, depth: int | None) -> str:
    hint = f"without network, download {url} elsewhere and put it at {dest}"
    if depth is not None:
        hint += (f" (or: python -m distinajax.convert fetch-weights --depth {depth} "
                 f"--file {dest.name})")
    return hint


def imagenet_weights(depth: int, *, log: Log | None = None) -> Path:
    """The converted ImageNet ResNet-`depth` (torch names), downloading it if needed."""
    log = log or _quiet
    name = imagenet_file(depth)
    pth = cache_dir() / name
    conv = converted_path(pth)
    if _usable(conv, hash_prefix(name), log):
        return conv
    if not pth.exists():
        url = imagenet_url(depth)
        download(url, pth, expected=hash_prefix(name), hint=_place_hint(url, pth, depth),
                 log=log)
    return convert_cached(pth, expected=hash_prefix(name), log=log)


def url_weights(url: str, *, log: Log | None = None) -> Path:
    """A weights file at an http(s) URL, cached under `url-<sha256(url)[:12]>/<name>`."""
    log = log or _quiet
    name = Path(urllib.parse.urlparse(url).path).name
    if not name or name in (".", ".."):
        raise WeightDownloadError(url, f"{url}: the URL names no file")
    pth = cache_dir() / f"url-{hashlib.sha256(url.encode()).hexdigest()[:12]}" / name
    expected = hash_prefix(name)
    if pth.suffix.lower() in (".safetensors", ".npz"):  # no pickle: read as it is
        if not pth.exists():
            download(url, pth, expected=expected, hint=_place_hint(url, pth, None), log=log)
        return pth
    conv = converted_path(pth)
    if _usable(conv, expected, log):
        return conv
    if not pth.exists():
        download(url, pth, expected=expected, hint=_place_hint(url, pth, None), log=log)
    return convert_cached(pth, expected=expected, log=log)


def _reason(e: BaseException) -> str:
    if isinstance(e, urllib.error.HTTPError):
        return f"HTTP {e.code} {e.reason}"
    if isinstance(e, urllib.error.URLError):
        return str(e.reason)
    return f"{type(e).__name__}: {e}" if str(e) else type(e).__name__


def download(url: str, dest: Path, *, expected: str | None, hint: str,
             log: Log | None = None, timeout: float = TIMEOUT_S) -> Path:
    """Fetches `url` into `dest` through a temporary file in the same folder, renamed into
    place only when complete (Content-Length) and, with `expected`, when its sha256 starts
    with it. On any failure nothing is left behind and `WeightDownloadError` says why."""
    log = log or _quiet
    dest.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=".part", dir=dest.parent)
    tmp: Path | None = Path(tmp_name)
    h = hashlib.sha256()
    got = 0
    try:
        with os.fdopen(fd, "wb") as f:
            log(f"downloading {url} -> {dest}")
            try:
                resp = urllib.request.urlopen(url, timeout=timeout)
            except _NET_ERRORS as e:
                raise WeightDownloadError(
                    url, f"cannot download {url} ({_reason(e)}); {hint}") from None
            with resp:
                length = resp.headers.get("Content-Length")
                want = int(length) if length and length.strip().isdigit() else None
                while True:
                    try:
                        chunk = resp.read(_CHUNK)
                    except _NET_ERRORS as e:
                        raise WeightDownloadError(
                            url, f"download of {url} broke off after {got} bytes "
                                 f"({_reason(e)}); nothing was kept: run again, or {hint}"
                        ) from None
                    if not chunk:
                        break
                    f.write(chunk)  # a full disk raises here, as itself
                    h.update(chunk)
                    got += len(chunk)
            if want is not None and got != want:
                raise WeightDownloadError(
                    url, f"download of {url} incomplete: {got} of {want} bytes (the "
                         f"connection closed early); nothing was kept: run again, or {hint}")
            f.flush()
            os.fsync(f.fileno())
        digest = h.hexdigest()
        if expected is not None and not digest.startswith(expected):
            raise WeightDownloadError(
                url, f"{url}: sha256 {digest[:16]}... does not start with {expected} (the "
                     "prefix in its name): damaged in transit or not the published file; "
                     f"nothing was kept: run again, or {hint}")
        os.replace(tmp, dest)
        tmp = None
        log(f"downloaded {got / 1e6:.1f} MB, sha256 {digest[:16]}...")
    finally:
        if tmp is not None:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
    return dest


def _usable(conv: Path, expected: str | None, log: Log) -> bool:
    """Whether a converted file exists, is readable and was made from the expected source."""
    if not conv.exists():
        return False
    from safetensors import SafetensorError, safe_open

    try:
        with safe_open(str(conv), framework="numpy") as f:
            meta = f.metadata() or {}
    except (SafetensorError, OSError, ValueError) as e:
        log(f"note: {conv} is damaged ({e}); converting again")
        return False
    source = meta.get("sha256", "")
    return meta.get("format") == CONVERTED_FORMAT and (
        expected is None or source.startswith(expected))


def convert_cached(pth: Path, *, expected: str | None, log: Log | None = None) -> Path:
    """Verifies `pth` (sha256 prefix), reads it without torch and writes the converted
    `<name>.safetensors` beside it (atomically) -> that path."""
    from safetensors.numpy import save_file

    from distinajax.interop.torch_import import load_state_dict

    log = log or _quiet
    digest = sha256_file(pth)
    if expected is not None and not digest.startswith(expected):
        raise WeightFileError(pth, f"sha256 {digest[:16]}... does not start with {expected}, "
                                   "the prefix in its name: not the published file or "
                                   "damaged; delete it and download it again")
    sd = load_state_dict(pth)
    conv = converted_path(pth)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{conv.name}.", suffix=".part", dir=pth.parent)
    os.close(fd)
    try:
        save_file({k: v for k, v in sd.items()}, tmp_name,
                  metadata={"format": CONVERTED_FORMAT, "source": pth.name, "sha256": digest})
        os.replace(tmp_name, conv)
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp_name)
    log(f"converted {pth.name} -> {conv} ({len(sd)} arrays; reused from now on)")
    return conv


def place_imagenet_file(depth: int, file: str | Path, *, log: Log | None = None) -> Path:
    """Puts a manually downloaded ImageNet file into the cache (verified against the
    published name's hash, copied atomically) and converts it -> the converted path."""
    log = log or _quiet
    src = Path(file).expanduser()
    name = imagenet_file(depth)
    if not src.is_file():
        raise FileNotFoundError(f"weights file {src} not found (download "
                                f"{imagenet_url(depth)} first)")
    expected = hash_prefix(name)
    digest = sha256_file(src)
    if expected is not None and not digest.startswith(expected):
        raise WeightFileError(src, f"sha256 {digest[:16]}... is not that of {name} (starts "
                                   f"with {expected}): download {imagenet_url(depth)} again")
    dest = cache_dir() / name
    dest.parent.mkdir(parents=True, exist_ok=True)
    if src.resolve() != dest.resolve():
        fd, tmp_name = tempfile.mkstemp(prefix=f".{name}.", suffix=".part", dir=dest.parent)
        os.close(fd)
        try:
            shutil.copyfile(src, tmp_name)
            os.replace(tmp_name, dest)
        finally:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp_name)
        log(f"placed {src} at {dest}")
    return convert_cached(dest, expected=expected, log=log)
