"""The GPU check's driver (benchmarks/gpu_check.sh calls it): install offline, run the fast
tests, time JAX against PyTorch, and write one JSON + Markdown report.

    python benchmarks/gpu_check.py install [--wheelhouse wheelhouse] [--dry-run] --out DIR
    python benchmarks/gpu_check.py run [--cpu] --out DIR [--budget-s 520]
    python benchmarks/gpu_check.py wheel-list        # what benchmarks/fetch_wheels.sh fetches
    python benchmarks/gpu_check.py render --out DIR  # report.md again from report.json

Stages of `run`, each in its own process with its own time limit inside one overall budget
(a stage that fails or runs out of time is recorded, and the next one starts):

  tests   pytest -m "not slow" on the accelerator (test_gpu_check itself left out)
  torch   benchmarks/torch_reference.py on the same device, per depth and dtype
  jax     per depth: train img/s at each --train-batches, inference ms/img at each
          --infer-batches (forward + decode + NMS, both NMS paths), each dtype; every
          measurement is written as it finishes, so a stage cut by its limit keeps its rows

Synthetic inputs as benchmarks/bench_model.py: normal-noise images, 3 boxes per image; for
inference the zero-initialised output kernels get small random values and the class bias one
shift, so that about --candidates (anchor, class) scores per image pass the threshold.

This file imports only the standard library at the top: `install` runs before anything of
the project (or grain) is importable.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import re
import signal
import statistics
import subprocess
import sys
import time
import zipfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]

# On the GPU machine these come with jax/torch (the listed ones, and what those packages
# pull in): never fetched, never installed over.
PREINSTALLED = {
    "jax", "jaxlib", "flax", "optax", "orbax-checkpoint", "opencv-python",
    "opencv-python-headless", "torch", "torchvision", "numpy", "protobuf", "absl-py",
    "etils", "pillow", "msgpack", "typing-extensions", "tensorstore", "ml-dtypes",
    "opt-einsum", "scipy", "pyyaml", "rich", "treescope", "chex", "toolz",
}
# Not needed on the GPU machine (the linter: no test runs it).
NOT_FETCHED = {"ruff"}
# One import, several distributions: any of them satisfies the requirement.
ALIASES = {"opencv-python-headless": ("opencv-python-headless", "opencv-python",
                                      "opencv-contrib-python", "opencv-contrib-python-headless")}

GPU_PLAN = {"depths": [50, 101, 18], "canvas": "320x1024", "dtypes": ["bfloat16", "float32"],
            "train_batches": [16, 1], "infer_batches": [8, 1], "runs": 10, "warmup": 2,
            "candidates": 300, "torch_batches": [1, 8, 16], "tests": [], "widths": None}
CPU_PLAN = {"depths": [18], "canvas": "96x320", "dtypes": ["float32"], "train_batches": [1],
            "infer_batches": [1], "runs": 2, "warmup": 1, "candidates": 50,
            "torch_batches": [1], "tests": ["tests/test_config.py"], "widths": 32}
STAGE_LIMITS = {"tests": 150, "torch": 45, "jax": 200}  # seconds, each (GPU; CPU: x2)
RESERVE_S = 15  # kept back at the end for the report


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _now() -> str:
    return dt.datetime.now().isoformat(timespec="seconds")


# ------------------------------------------------------------------------------- install


def _requirement(line: str) -> tuple[str, str] | None:
    """'name[extra] >= 1; marker' -> (normalised name, marker) or None for an extra's."""
    req, _, marker = line.partition(";")
    if "extra" in marker:
        return None
    name = re.match(r"\s*([A-Za-z0-9_.\-]+)", req)
    return (_norm(name.group(1)), marker.strip()) if name else None


def _marker_ok(marker: str) -> bool:
    if not marker:
        return True
    try:
        from packaging.markers import Marker
    except ImportError:  # pip always carries one
        from pip._vendor.packaging.markers import Marker  # type: ignore[no-redef]
    return Marker(marker).evaluate()


def project_requirements() -> list[str]:
    """The project's dependencies and its `test` extra (pyproject.toml), normalised names."""
    import tomllib

    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    lines = list(meta["dependencies"]) + list(meta["optional-dependencies"]["test"])
    return [r[0] for r in map(_requirement, lines) if r and _marker_ok(r[1])]


def _wheel_requires(wheel: Path) -> list[str]:
    with zipfile.ZipFile(wheel) as z:
        meta = next(n for n in z.namelist() if n.endswith(".dist-info/METADATA"))
        text = z.read(meta).decode("utf-8", "replace")
    out = []
    for line in text.splitlines():
        if line.startswith("Requires-Dist:"):
            r = _requirement(line.split(":", 1)[1])
            if r and _marker_ok(r[1]):
                out.append(r[0])
    return out


def _wheels_by_name(wheelhouse: Path) -> dict[str, list[Path]]:
    out: dict[str, list[Path]] = {}
    for w in sorted(wheelhouse.glob("*.whl")) if wheelhouse.is_dir() else []:
        out.setdefault(_norm(w.name.split("-")[0]), []).append(w)
    return out


def plan_install(wanted: Sequence[str], installed: Callable[[str], str | None],
                 wheels: dict[str, list[Path]]) -> dict[str, Any]:
    """What to install so that `wanted` and everything they need is present.

    installed(name) -> version or None. A missing package is installed from its wheel, and
    that wheel's own requirements are checked the same way. -> {present: {name: version},
    install: [names], unavailable: [names without a wheel]}.
    """
    present: dict[str, str] = {}
    install: list[str] = []
    unavailable: list[str] = []
    todo, seen = list(wanted), set()
    while todo:
        name = todo.pop(0)
        if name in seen:
            continue
        seen.add(name)
        version = installed(name)
        if version is not None:
            present[name] = version
        elif name in wheels:
            install.append(name)
            todo.extend(_wheel_requires(wheels[name][0]))
        else:
            unavailable.append(name)
    return {"present": present, "install": install, "unavailable": unavailable}


def _installed_version(name: str) -> str | None:
    import importlib.metadata as md

    for alias in ALIASES.get(name, (name,)):
        try:
            return md.version(alias)
        except md.PackageNotFoundError:
            continue
    return None


def cmd_install(args: argparse.Namespace) -> int:
    """Installs what the environment lacks from `--wheelhouse`, offline and --no-deps, then the
    project itself (editable). Writes install.json; exit 1 when something is missing after."""
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    wheelhouse = Path(args.wheelhouse)
    wanted = [r for r in project_requirements() if r not in NOT_FETCHED]
    plan = plan_install(wanted, _installed_version, _wheels_by_name(wheelhouse))
    rec: dict[str, Any] = {"name": "install", "python": sys.version.split()[0],
                           "wheelhouse": str(wheelhouse), **plan, "commands": []}
    pip = [sys.executable, "-m", "pip", "install", "--no-index", "--find-links",
           str(wheelhouse), "--no-deps", "--disable-pip-version-check"]
    commands = [pip + plan["install"]] if plan["install"] else []
    commands.append(pip + ["-e", str(ROOT)])
    status, notes = "ok", []
    with (out / "install.log").open("w") as log:
        for cmd in commands:
            rec["commands"].append(" ".join(cmd))
            if args.dry_run:
                continue
            rc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT).returncode
            if rc:
                status = "failed"
                notes.append(f"`{' '.join(cmd[3:6])} ...` exited {rc} (see install.log)")
    if args.dry_run:
        status = "skipped"
        notes.append("dry run (--cpu: the current environment is used as it is)")
    expected = [n for n in plan["unavailable"] if n in PREINSTALLED]
    fetchable = [n for n in plan["unavailable"] if n not in PREINSTALLED]
    if plan["unavailable"]:
        status = "failed" if status != "skipped" else status
    if expected:
        notes.append(f"{', '.join(expected)} missing: this machine should have them "
                     "preinstalled (jax with CUDA, flax, optax, orbax, OpenCV, torch)")
    if fetchable:
        notes.append(f"no wheel in {wheelhouse} for {', '.join(fetchable)}: run "
                     "benchmarks/fetch_wheels.sh where there is network and carry wheelhouse/")
    rec.update(status=status, seconds=round(time.time() - t0, 1), detail="; ".join(notes),
               log="install.log")
    (out / "install.json").write_text(json.dumps(rec, indent=1) + "\n")
    print(f"install: {status}; installed {plan['install'] or 'nothing'}"
          + (f"; {rec['detail']}" if notes else ""), flush=True)
    return 0 if status in ("ok", "skipped") else 1


def build_requirements() -> list[str]:
    """pyproject's build-system requires (the editable install's backend), as written: pip's
    build isolation installs them from the wheelhouse, offline."""
    import tomllib

    return list(tomllib.loads((ROOT / "pyproject.toml").read_text())["build-system"]
                ["requires"])


def cmd_wheel_list(args: argparse.Namespace) -> int:
    """Requirement lines for `pip download` of everything the GPU machine may lack: the
    project's requirements and theirs (name==version of this environment) minus PREINSTALLED
    and NOT_FETCHED, and the build backend (pyproject's spec)."""
    import importlib.metadata as md

    wanted, seen, todo = build_requirements(), set(), project_requirements()
    while todo:
        name = todo.pop(0)
        if name in seen or name in PREINSTALLED | NOT_FETCHED or name == "distinajax":
            continue
        seen.add(name)
        version = _installed_version(name)
        if version is None:
            print(f"wheel-list: {name} is not installed here; install the project's test "
                  "extra first (pip install -e '.[test]')", file=sys.stderr)
            return 1
        wanted.append(f"{name}=={version}")
        for line in md.distribution(name).requires or []:
            r = _requirement(line)
            if r and _marker_ok(r[1]):
                todo.append(r[0])
    print("\n".join(wanted))
    return 0


# ---------------------------------------------------------------------------------- stages


def run_stage(name: str, cmd: Sequence[str], limit_s: float, log: Path,
              env: dict[str, str] | None = None) -> dict[str, Any]:
    """Runs `cmd` with a time limit: SIGINT at the limit (pytest still reports what ran),
    SIGKILL 20 s later. -> {name, status ok|failed|timeout, rc, seconds, log}."""
    t0 = time.time()
    with log.open("w") as f:
        proc = subprocess.Popen(list(cmd), stdout=f, stderr=subprocess.STDOUT, cwd=ROOT,
                                env=env, start_new_session=True)
        timed_out = False
        try:
            rc = proc.wait(timeout=max(limit_s, 1.0))
        except subprocess.TimeoutExpired:
            timed_out = True
            os.killpg(proc.pid, signal.SIGINT)
            try:
                rc = proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                rc = proc.wait()
    status = "timeout" if timed_out else ("ok" if rc == 0 else "failed")
    rec = {"name": name, "status": status, "rc": rc, "seconds": round(time.time() - t0, 1),
           "limit_s": round(limit_s), "log": log.name}
    if status != "ok":
        tail = [ln for ln in log.read_text(errors="replace").splitlines() if ln.strip()][-3:]
        rec["detail"] = (f"stopped at its {limit_s:.0f} s limit; " if timed_out else
                         f"exit code {rc}; ") + " | ".join(t[:200] for t in tail)
    return rec


_PYTEST_COUNT = re.compile(r"(\d+) (passed|failed|skipped|errors?|deselected|xfailed|xpassed)")


def parse_pytest(text: str) -> dict[str, Any]:
    """Counts from pytest's summary line and the FAILED/ERROR lines of `-rfE`."""
    counts: dict[str, Any] = {}
    for line in reversed(text.splitlines()):
        if re.search(r"\bin [\d.]+s\b", line) and _PYTEST_COUNT.search(line):
            for n, what in _PYTEST_COUNT.findall(line):
                counts["errors" if what.startswith("error") else what] = int(n)
            break
    counts["failures"] = [ln.split(" ", 1)[1][:200] for ln in text.splitlines()
                          if ln.startswith(("FAILED ", "ERROR "))]
    return counts


# -------------------------------------------------------------------------- JAX (worker)


def _synthetic_batch(cfg: Any, bsz: int, seed: int = 0) -> dict[str, Any]:
    """As bench_model.synthetic_batch: noise images, 3 boxes per image, no ignore regions."""
    import numpy as np

    rng = np.random.default_rng(seed)
    h, w = cfg.data.canvas
    m, mi = cfg.data.max_boxes, cfg.data.max_ignore
    boxes = np.zeros((bsz, m, 4), np.float32)
    bw = (0.03 + 0.09 * rng.random((bsz, 3))) * w
    bh = (0.08 + 0.17 * rng.random((bsz, 3))) * h
    x1, y1 = rng.random((bsz, 3)) * (w - bw), rng.random((bsz, 3)) * (h - bh)
    boxes[:, :3] = np.stack([x1, y1, x1 + bw, y1 + bh], -1)
    valid = np.zeros((bsz, m), bool)
    valid[:, :3] = True
    labels = np.full((bsz, m), -1, np.int32)
    labels[:, :3] = rng.integers(0, cfg.model.num_classes, (bsz, 3))
    dists = np.zeros((bsz, m), np.float32)
    dists[:, :3] = 5 + 55 * rng.random((bsz, 3))
    return {"image": rng.normal(size=(bsz, h, w, 3)).astype(np.float32), "boxes": boxes,
            "labels": labels, "distances": dists, "box_valid": valid,
            "ignore_boxes": np.zeros((bsz, mi, 4), np.float32),
            "ignore_valid": np.zeros((bsz, mi), bool), "valid": np.ones((bsz,), bool)}


def _times(fn: Callable[[], Any], runs: int, warmup: int) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def measurement_plan(plan: dict[str, Any]) -> list[tuple[str, int, str]]:
    """(kind, batch, dtype) in the order measured: per dtype the larger batches first
    (the GPU targets), inference before training."""
    out = []
    for i in range(max(len(plan["train_batches"]), len(plan["infer_batches"]))):
        for dtype in plan["dtypes"]:
            if i < len(plan["infer_batches"]):
                out.append(("infer", plan["infer_batches"][i], dtype))
            if i < len(plan["train_batches"]):
                out.append(("train", plan["train_batches"][i], dtype))
    return out


def cmd_jax_case(args: argparse.Namespace) -> int:
    """One depth: every measurement of measurement_plan, each appended to --rows at once."""
    plan = json.loads(args.plan)
    if args.platform:
        os.environ["JAX_PLATFORMS"] = args.platform
    import jax
    import jax.numpy as jnp
    import numpy as np

    from distinajax import config as config_lib
    from distinajax.anchors import AnchorGenerator
    from distinajax.decode import make_decode_fn
    from distinajax.losses import make_detection_loss
    from distinajax.matching import Matcher
    from distinajax.models import build_model
    from distinajax.nms import make_nms_fn
    from distinajax.optim import make_optimizer
    from distinajax.runs.state import create_train_state
    from distinajax.training.train_step import make_train_step

    h, w = (int(v) for v in plan["canvas"].lower().split("x"))
    model_over: dict[str, Any] = {"depth": args.depth}
    if plan.get("widths"):
        model_over.update(fpn_channels=plan["widths"], head_channels=plan["widths"])
    cfg = config_lib.replace(config_lib.Config(), model=model_over, data={"canvas": (h, w)})
    ec = cfg.eval
    anchors = AnchorGenerator.from_config(cfg.anchors, cfg.model.levels)(cfg.data.canvas)
    tx, schedule = make_optimizer(cfg.optim, 1000)
    loss_fn = make_detection_loss(cfg.loss)
    matcher = Matcher.from_config(cfg.anchors)
    rows = Path(args.rows)
    dev = jax.devices()[0]
    base = {"depth": args.depth, "canvas": plan["canvas"], "device": dev.device_kind,
            "platform": dev.platform}

    def emit(rec: dict[str, Any]) -> None:
        with rows.open("a") as f:
            f.write(json.dumps({**base, **rec}) + "\n")
        print(json.dumps({**base, **rec}), flush=True)

    t0 = time.perf_counter()
    # Parameters are float32 whatever the compute dtype: one init serves both.
    _, state0 = create_train_state(cfg, tx, jax.random.key(16))
    jax.block_until_ready(state0)
    emit({"kind": "init", "seconds": time.perf_counter() - t0})
    perturbed = infer_vars = None
    decode = make_decode_fn(anchors.boxes, anchors.levels, cfg.data.canvas,
                            pre_nms_topk=ec.pre_nms_topk)
    nms = make_nms_fn(score_threshold=ec.score_threshold, iou_threshold=ec.nms_iou,
                      max_detections=ec.max_detections)
    for kind, bsz, dtype in measurement_plan(plan):
        model = build_model(config_lib.replace(cfg, model={"dtype": dtype}).model,
                            cfg.anchors.num_anchors)
        host = _synthetic_batch(cfg, bsz)
        rec: dict[str, Any] = {"kind": kind, "batch": bsz, "dtype": dtype}
        if kind == "train":
            batch = jax.device_put(host)
            step = make_train_step(model, tx, schedule, loss_fn, anchors.boxes, matcher)
            state = jax.tree.map(jnp.copy, state0)  # the step donates its input
            t0 = time.perf_counter()
            compiled = step.lower(state, batch).compile()
            rec["compile_s"] = time.perf_counter() - t0
            box = [state]

            def one(compiled=compiled, batch=batch, box=box):
                box[0], metrics = compiled(box[0], batch)
                jax.block_until_ready(metrics)
                return metrics

            ts = _times(one, plan["runs"], plan["warmup"])
            s = statistics.median(ts)
            rec.update(runs=ts, median_s=s, img_s=bsz / s, loss=float(one()["loss"]))
            del box, state, compiled
        else:
            if perturbed is None:
                perturbed = _perturb_outputs(state0.variables())
            images = jax.device_put(host["image"])
            fwd = jax.jit(lambda v, x, model=model: decode(model.apply(v, x, train=False)))
            t0 = time.perf_counter()
            fwd_c = fwd.lower(perturbed, images).compile()
            rec["compile_s"] = time.perf_counter() - t0
            if infer_vars is None:  # values only: the compiled program serves both
                scores = np.asarray(fwd_c(perturbed, images)["scores"])
                infer_vars = _shift_class_bias(perturbed, scores, plan["candidates"],
                                               ec.score_threshold)
            rec.update(_time_inference(fwd_c, nms, infer_vars, images, w / 1242.0, ec,
                                       plan["runs"], plan["warmup"]))
        emit(rec)
    return 0


def _time_inference(fwd_c: Callable, nms: Callable, variables: Any, images: Any, scale: float,
                    ec: Any, runs: int, warmup: int) -> dict[str, Any]:
    """ms/img of forward + decode (fwd_c, compiled) + NMS to host Detections, with the device
    NMS (`distinajax.nms`) and with the host one (OpenCV), and each NMS alone (ms/batch)."""
    import jax
    import numpy as np

    from distinajax.inference.postprocess import to_detections

    bsz = images.shape[0]
    scales = np.full(bsz, scale)  # originals of KITTI size
    sizes = np.tile([[375, 1242]], (bsz, 1))
    kw = dict(score_threshold=ec.score_threshold, iou_threshold=ec.nms_iou,
              max_detections=ec.max_detections)

    def device_path():
        return to_detections(jax.device_get(nms(fwd_c(variables, images))), scales, sizes)

    def host_path():
        return to_detections(jax.device_get(fwd_c(variables, images)), scales, sizes, **kw)

    kept = float(np.mean([len(d.scores) for d in device_path()]))
    td = _times(device_path, runs, warmup)
    th = _times(host_path, runs, warmup)
    decoded = jax.block_until_ready(fwd_c(variables, images))
    host_dec = jax.device_get(decoded)
    tn_dev = _times(lambda: jax.block_until_ready(nms(decoded)), runs, 1)
    tn_host = _times(lambda: to_detections(host_dec, scales, sizes, **kw), runs, 1)
    return {"runs": td, "median_s": statistics.median(td),
            "ms_per_img": 1e3 * statistics.median(td) / bsz,
            "host_nms_ms_per_img": 1e3 * statistics.median(th) / bsz,
            "nms_device_ms": 1e3 * statistics.median(tn_dev),
            "nms_host_ms": 1e3 * statistics.median(tn_host), "kept_per_img": kept}


def _perturb_outputs(variables: Any) -> Any:
    """A fresh init has zero output kernels (every score at the prior, under the threshold):
    small random values there, as benchmarks/bench_model.py does."""
    import jax
    import numpy as np

    leaves, treedef = jax.tree.flatten(variables)
    keys = jax.random.split(jax.random.key(1), len(leaves))
    return jax.tree.unflatten(treedef, [
        0.01 * jax.random.normal(k, x.shape, x.dtype) if x.ndim > 1 and not np.any(x) else x
        for k, x in zip(keys, leaves, strict=True)])


def _shift_class_bias(variables: Any, scores: Any, candidates: int, threshold: float) -> Any:
    """The class bias shifted so that ~`candidates` scores per image pass `threshold`;
    scores [B, T] is decode's top-k (sorted), a shift moves every logit alike."""
    import numpy as np

    kth = float(np.median(scores[:, min(max(candidates, 1), scores.shape[1]) - 1]))
    kth = min(max(kth, 1e-7), 1 - 1e-7)
    shift = float(np.log(threshold / (1 - threshold)) - np.log(kth / (1 - kth)))
    params = dict(variables["params"])
    cls = dict(params["classification"])
    cls["output"] = {**cls["output"], "bias": cls["output"]["bias"] + shift}
    params["classification"] = cls
    return {**variables, "params": params}


# ------------------------------------------------------------------------------ the run


def _meta(mode: str, python: str, env: dict[str, str]) -> dict[str, Any]:
    probe = ("import json, jax; d = jax.devices()[0]; print(json.dumps({'jax': jax.__version__,"
             " 'platform': d.platform, 'device_kind': d.device_kind, 'device_count': "
             "jax.device_count()}))")
    info: dict[str, Any] = {"mode": mode, "date": _now(), "host": platform.node(),
                            "python": sys.version.split()[0], "cpus": os.cpu_count(),
                            "command": " ".join([Path(python).name, *sys.argv])}
    try:
        out = subprocess.run([python, "-c", probe], capture_output=True, text=True,
                             timeout=120, cwd=ROOT, env=env)
        info.update(json.loads(out.stdout.strip().splitlines()[-1]))
    except (subprocess.TimeoutExpired, json.JSONDecodeError, IndexError) as e:
        info["jax_error"] = f"{type(e).__name__}: could not start jax"
    info["torch"] = _installed_version("torch")
    try:
        gpu = subprocess.run(["nvidia-smi", "--query-gpu=name,driver_version,memory.total",
                              "--format=csv,noheader"], capture_output=True, text=True,
                             timeout=30)
        info["nvidia_smi"] = gpu.stdout.strip() or None
    except (OSError, subprocess.TimeoutExpired):
        info["nvidia_smi"] = None
    return info


def cmd_run(args: argparse.Namespace) -> int:
    t_start = time.time()
    mode = "cpu" if args.cpu else "gpu"
    plan = dict(CPU_PLAN if args.cpu else GPU_PLAN)
    for key in ("depths", "dtypes", "train_batches", "infer_batches", "tests"):
        if getattr(args, key) is not None:
            plan[key] = getattr(args, key)
    for key in ("canvas", "runs"):
        if getattr(args, key) is not None:
            plan[key] = getattr(args, key)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    budget = args.budget_s
    scale = 2 if args.cpu else 1
    deadline = t_start + budget - RESERVE_S

    def remaining() -> float:
        return max(deadline - time.time(), 0.0)

    def left(limit: float) -> float:
        return min(limit, remaining())

    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    if args.cpu:
        env["JAX_PLATFORMS"] = "cpu"
        # A rehearsal of the stages, not a measurement: XLA's backend optimisations would
        # double its compile time.
        if "xla_backend_optimization_level" not in env.get("XLA_FLAGS", ""):
            env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "")
                                + " --xla_backend_optimization_level=0").strip()
    # Compiled programs persist in the repository's cache: a rerun on the same machine skips
    # the compiles (the time they took is still reported from the first run's rows).
    env.setdefault("JAX_COMPILATION_CACHE_DIR", str(ROOT / ".cache" / "jax"))
    report: dict[str, Any] = {"meta": _meta(mode, sys.executable, env), "plan": plan,
                              "stages": [], "tests": None, "jax": [], "torch": []}
    inst = out / "install.json"
    if inst.exists():
        report["stages"].append(json.loads(inst.read_text()))
    elif args.install_rc:  # it died before writing its record (124: its time limit)
        report["stages"].append({"name": "install", "status": "failed",
                                 "detail": f"the install step exited {args.install_rc} "
                                           "without a record"})
    else:
        report["stages"].append({"name": "install", "status": "skipped", "detail":
                                 "not run (`gpu_check.py install` writes install.json)"})

    def skipped(name: str, why: str) -> None:
        report["stages"].append({"name": name, "status": "skipped", "detail": why})

    # 1. the fast tests on the accelerator
    if plan["tests"] == ["none"]:
        skipped("tests", "--tests none")
    elif remaining() < 30:
        skipped("tests", "no time left in the budget")
    else:
        cmd = [sys.executable, "-m", "pytest", "-q", "-rfE", "-p", "no:cacheprovider",
               "-m", "not slow", "--ignore", "tests/test_gpu_check.py", *plan["tests"]]
        # Tests start processes of their own: none may hold most of the GPU's memory.
        rec = run_stage("tests", cmd, left(STAGE_LIMITS["tests"] * scale), out / "tests.log",
                        {**env, "XLA_PYTHON_CLIENT_PREALLOCATE": "false"})
        report["tests"] = parse_pytest((out / "tests.log").read_text(errors="replace"))
        n = report["tests"]
        rec["detail"] = (f"{n.get('passed', 0)} passed, {n.get('failed', 0)} failed, "
                         f"{n.get('errors', 0)} errors, {n.get('skipped', 0)} skipped"
                         + (f"; {rec['detail']}" if rec.get("detail") else ""))
        report["stages"].append(rec)
        _write(out, report)

    # 2. PyTorch on the same device (eager: no compile, so it goes first and fast)
    if _installed_version("torch") is None:
        skipped("torch", "torch is not installed here: no PyTorch comparison")
    else:
        device = "cpu" if args.cpu else "cuda"
        for depth in plan["depths"]:
            for dtype in plan["dtypes"]:
                name = f"torch ResNet-{depth} {dtype}"
                if remaining() < 10:
                    skipped(name, "no time left in the budget")
                    continue
                js = out / f"torch_{depth}_{dtype}.json"
                cmd = [sys.executable, str(ROOT / "benchmarks" / "torch_reference.py"),
                       "--depths", str(depth), "--canvas", plan["canvas"], "--batch",
                       *map(str, plan["torch_batches"]), "--runs", str(plan["runs"]),
                       "--warmup", str(plan["warmup"]), "--device", device, "--dtype", dtype,
                       "--candidates", str(plan["candidates"]), "--out", str(js)]
                rec = run_stage(name, cmd, left(STAGE_LIMITS["torch"] * scale),
                                out / f"torch_{depth}_{dtype}.log", env)
                if js.exists():
                    report["torch"].extend(json.loads(js.read_text())["rows"])
                report["stages"].append(rec)
                _write(out, report)

    # 3. JAX, one process per depth
    rows = out / "jax_rows.jsonl"
    rows.unlink(missing_ok=True)
    for depth in plan["depths"]:
        name = f"jax ResNet-{depth}"
        if remaining() < 20:
            skipped(name, "no time left in the budget")
            continue
        cmd = [sys.executable, str(Path(__file__).resolve()), "jax-case", "--depth",
               str(depth), "--plan", json.dumps(plan), "--rows", str(rows),
               "--platform", "cpu" if args.cpu else ""]
        before = _read_rows(rows)
        rec = run_stage(name, cmd, left(STAGE_LIMITS["jax"] * scale),
                        out / f"jax_{depth}.log", env)
        done = [r for r in _read_rows(rows)[len(before):] if r["kind"] != "init"]
        want = len(measurement_plan(plan))
        rec["measurements"] = f"{len(done)} of {want}"
        if rec["status"] == "ok" and len(done) < want:
            rec["status"] = "partial"
        report["stages"].append(rec)
        report["jax"] = _read_rows(rows)
        _write(out, report)

    report["meta"]["wall_s"] = round(time.time() - t_start, 1)
    report["comparison"] = compare(report["jax"], report["torch"])
    report["targets"] = targets(report["jax"], report["comparison"], report["meta"])
    _write(out, report)
    print((out / "report.md").read_text())
    bad = [s["name"] for s in report["stages"] if s["status"] in ("failed", "timeout")]
    print(f"report: {out / 'report.json'} and {out / 'report.md'}"
          + (f"; stages not ok: {', '.join(bad)}" if bad else ""), flush=True)
    return 0


def _read_rows(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:  # a line cut by a kill
            continue
    return out


def compare(jax_rows: list[dict], torch_rows: list[dict]) -> list[dict[str, Any]]:
    """JAX against PyTorch per (depth, dtype, kind, batch): train img/s, inference ms/img."""
    tr = {(r["depth"], r.get("dtype", "float32"), r["batch"]): r for r in torch_rows}
    out = []
    for r in jax_rows:
        if r["kind"] not in ("train", "infer"):
            continue
        t = tr.get((r["depth"], r["dtype"], r["batch"]), {})
        if r["kind"] == "train":
            j, p = r["img_s"], t.get("train_img_s")
            speedup = j / p if p else None  # > 1: JAX faster
        else:
            j = r["ms_per_img"]
            p = 1e3 * t["infer_s"] / r["batch"] if t.get("infer_s") else None
            speedup = p / j if p else None
        out.append({"depth": r["depth"], "dtype": r["dtype"], "kind": r["kind"],
                    "batch": r["batch"], "jax": j, "torch": p, "jax_speedup": speedup})
    return out


def targets(jax_rows: list[dict], comparison: list[dict], meta: dict) -> list[dict[str, Any]]:
    """The GPU targets (stated for an H100), checked where measured."""

    def find(kind: str, depth: int, dtype: str, batch: int) -> dict | None:
        return next((r for r in jax_rows if (r["kind"], r["depth"], r.get("dtype"), r.get("batch"))
                     == (kind, depth, dtype, batch)), None)

    out = []
    for dtype, limit in (("bfloat16", 2.0), ("float32", 5.0)):
        r = find("infer", 101, dtype, 8)
        out.append({"target": f"ResNet-101 inference, batch 8, {dtype}: <= {limit} ms/img",
                    "value": r and r["ms_per_img"], "met": r and r["ms_per_img"] <= limit})
    r = find("train", 50, "bfloat16", 16)
    out.append({"target": "ResNet-50 training, batch 16, bfloat16: >= 200 img/s",
                "value": r and r["img_s"], "met": r and r["img_s"] >= 200})
    both = [c for c in comparison if c["jax_speedup"] is not None]
    out.append({"target": "faster than PyTorch eager on the same device (every pair measured)",
                "value": min((c["jax_speedup"] for c in both), default=None),
                "met": all(c["jax_speedup"] > 1 for c in both) if both else None})
    if meta.get("mode") == "cpu":
        for t in out:
            t["met"] = None  # the targets are GPU numbers
    return out


# ------------------------------------------------------------------------------- report


def _f(x: Any, spec: str = ".2f") -> str:
    return "–" if x is None else format(x, spec)


def _x(ratio: float | None) -> str:
    return "–" if ratio is None else f"{ratio:.2f}x"


def render(report: dict[str, Any]) -> str:
    m = report["meta"]
    lines = ["# GPU check", "",
             f"- device: {m.get('device_kind', '?')} ({m.get('platform', '?')}, "
             f"{m.get('device_count', '?')} device(s)); nvidia-smi: {m.get('nvidia_smi')}",
             f"- jax {m.get('jax')}, torch {m.get('torch')}, python {m.get('python')}, "
             f"{m.get('cpus')} CPUs; mode {m['mode']}; {m['date']}; wall "
             f"{_f(m.get('wall_s'), '.0f')} s",
             f"- plan: {json.dumps(report['plan'])}", "", "## Stages", "",
             "| stage | status | seconds | detail |", "|---|---|---|---|"]
    for s in report["stages"]:
        detail = str(s.get("detail", "") or s.get("measurements", "")).replace("|", "/")
        lines.append(f"| {s['name']} | {s['status']} | {_f(s.get('seconds'), '.0f')} | "
                     f"{detail[:300]} |")
    comp = {(c["depth"], c["dtype"], c["kind"], c["batch"]): c
            for c in report.get("comparison", [])}
    train = [r for r in report["jax"] if r["kind"] == "train"]
    infer = [r for r in report["jax"] if r["kind"] == "infer"]
    if train:
        lines += ["", "## Training (img/s, median step after warm-up)", "",
                  "| backbone | dtype | batch | JAX img/s | PyTorch img/s | JAX speed-up | "
                  "compile s | loss |", "|---|---|---|---|---|---|---|---|"]
        for r in train:
            c = comp.get((r["depth"], r["dtype"], "train", r["batch"]), {})
            lines.append(f"| ResNet-{r['depth']} | {r['dtype']} | {r['batch']} | "
                         f"{_f(r['img_s'], '.1f')} | {_f(c.get('torch'), '.1f')} | "
                         f"{_x(c.get('jax_speedup'))} | {_f(r['compile_s'], '.0f')} | "
                         f"{_f(r.get('loss'), '.3f')} |")
    if infer:
        lines += ["", "## Inference (ms/img: forward + decode + NMS, to host detections)", "",
                  "| backbone | dtype | batch | JAX, device NMS | JAX, host NMS | PyTorch | "
                  "JAX speed-up | NMS alone device / host (ms/batch) | kept/img | compile s |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for r in infer:
            c = comp.get((r["depth"], r["dtype"], "infer", r["batch"]), {})
            lines.append(f"| ResNet-{r['depth']} | {r['dtype']} | {r['batch']} | "
                         f"{_f(r['ms_per_img'])} | {_f(r['host_nms_ms_per_img'])} | "
                         f"{_f(c.get('torch'))} | {_x(c.get('jax_speedup'))} | "
                         f"{_f(r['nms_device_ms'])} / {_f(r['nms_host_ms'])} | "
                         f"{_f(r['kept_per_img'], '.0f')} | {_f(r['compile_s'], '.0f')} |")
    if report.get("targets"):
        lines += ["", "## Targets (for an H100)", "", "| target | value | met |",
                  "|---|---|---|"]
        for t in report["targets"]:
            met = {True: "yes", False: "no", None: "–"}[t["met"]]
            lines.append(f"| {t['target']} | {_f(t['value'])} | {met} |")
    n = report.get("tests") or {}
    if n.get("failures"):
        lines += ["", "## Failed tests", ""] + [f"- {f}" for f in n["failures"][:50]]
    return "\n".join(lines) + "\n"


def _write(out: Path, report: dict[str, Any]) -> None:
    tmp = out / "report.json.tmp"
    tmp.write_text(json.dumps(report, indent=1, default=str) + "\n")
    tmp.replace(out / "report.json")
    (out / "report.md").write_text(render(report))


def cmd_render(args: argparse.Namespace) -> int:
    out = Path(args.out)
    (out / "report.md").write_text(render(json.loads((out / "report.json").read_text())))
    return 0


# --------------------------------------------------------------------------------- main


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    pi = sub.add_parser("install", help="install what is missing from the wheelhouse, offline")
    pi.add_argument("--wheelhouse", default=str(ROOT / "wheelhouse"))
    pi.add_argument("--dry-run", action="store_true", help="plan only (the --cpu mode)")
    pi.add_argument("--out", required=True)
    pr = sub.add_parser("run", help="tests, PyTorch and JAX timings, the report")
    pr.add_argument("--cpu", action="store_true", help="tiny sizes on the CPU (a rehearsal)")
    pr.add_argument("--out", required=True)
    pr.add_argument("--budget-s", type=float, default=520.0,
                    help="all stages together (the install step before is not counted)")
    pr.add_argument("--install-rc", type=int, default=0)
    pr.add_argument("--depths", type=int, nargs="+")
    pr.add_argument("--dtypes", nargs="+", choices=["float32", "bfloat16"])
    pr.add_argument("--train-batches", type=int, nargs="+")
    pr.add_argument("--infer-batches", type=int, nargs="+")
    pr.add_argument("--canvas")
    pr.add_argument("--runs", type=int)
    pr.add_argument("--tests", nargs="+",
                    help="pytest paths for the tests stage (default: the whole fast suite on "
                         "the GPU, tests/test_config.py with --cpu; 'none' skips it)")
    pj = sub.add_parser("jax-case", help="(internal) one depth's JAX measurements")
    pj.add_argument("--depth", type=int, required=True)
    pj.add_argument("--plan", required=True)
    pj.add_argument("--rows", required=True)
    pj.add_argument("--platform", default="")
    sub.add_parser("wheel-list", help="name==version of the wheels fetch_wheels.sh fetches")
    pd = sub.add_parser("render", help="report.md again from report.json")
    pd.add_argument("--out", required=True)
    args = p.parse_args(argv)
    return {"install": cmd_install, "run": cmd_run, "jax-case": cmd_jax_case,
            "wheel-list": cmd_wheel_list, "render": cmd_render}[args.cmd](args)


if __name__ == "__main__":
    sys.exit(main())
