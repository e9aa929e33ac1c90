"""benchmarks/gpu_check.sh: its CPU rehearsal end to end (every stage, the report's fields and
numbers), and the driver's parts: the offline install plan, stage limits and failures."""

from __future__ import annotations

import importlib.util
import json
import math
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SPEC = importlib.util.spec_from_file_location("gpu_check", ROOT / "benchmarks" / "gpu_check.py")
gpu_check = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(gpu_check)


def _positive(x) -> bool:
    return isinstance(x, int | float) and math.isfinite(x) and x > 0


@pytest.mark.slow
def test_cpu_rehearsal_writes_a_complete_report(tmp_path):
    out = tmp_path / "report"
    proc = subprocess.run(["bash", str(ROOT / "benchmarks" / "gpu_check.sh"), "--cpu", "--out",
                           str(out), "--python", sys.executable], cwd=ROOT, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    report = json.loads((out / "report.json").read_text())
    assert report["meta"]["mode"] == "cpu" and report["meta"]["platform"] == "cpu"
    stages = {s["name"]: s for s in report["stages"]}
    assert stages["install"]["status"] == "skipped" and stages["install"]["unavailable"] == []
    assert stages["tests"]["status"] == "ok" and report["tests"]["passed"] > 0
    assert report["tests"].get("failed", 0) == 0 and report["tests"]["failures"] == []
    if gpu_check._installed_version("torch") is None:
        assert stages["torch"]["status"] == "skipped" and "torch" in stages["torch"]["detail"]
    assert stages["jax ResNet-18"]["status"] == "ok"
    assert stages["jax ResNet-18"]["measurements"] == "2 of 2"

    rows = {r["kind"]: r for r in report["jax"]}
    train, infer = rows["train"], rows["infer"]
    assert (train["depth"], train["batch"], train["dtype"]) == (18, 1, "float32")
    for key in ("compile_s", "median_s", "img_s"):
        assert _positive(train[key]), (key, train[key])
    assert math.isfinite(train["loss"])
    for key in ("compile_s", "median_s", "ms_per_img", "host_nms_ms_per_img", "nms_device_ms",
                "nms_host_ms", "kept_per_img"):
        assert _positive(infer[key]), (key, infer[key])
    assert len(infer["runs"]) == report["plan"]["runs"]
    assert _positive(rows["init"]["seconds"])
    assert [t["met"] for t in report["targets"]] == [None] * 4  # GPU targets: not on a CPU

    md = (out / "report.md").read_text()
    assert "## Training" in md and "## Inference" in md and "| ResNet-18 | float32 | 1 |" in md
    for log in ("tests.log", "jax_18.log"):
        assert (out / log).stat().st_size > 0


def _run(out: Path, *options: str) -> dict:
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "gpu_check.py"), "run",
                           "--cpu", "--out", str(out), *options], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads((out / "report.json").read_text())
    return {s["name"]: s for s in report["stages"]}


def test_failing_stages_are_recorded_and_the_rest_goes_on(tmp_path):
    """The tests stage fails (no such file), the JAX stage too (no ResNet-19): both are
    recorded with their cause, one after the other, and the report is written."""
    stages = _run(tmp_path / "a", "--tests", "tests/no_such_test.py", "--depths", "19")
    assert stages["install"]["status"] == "skipped"  # `run` alone: said so
    assert stages["tests"]["status"] == "failed" and "exit code 4" in stages["tests"]["detail"]
    assert stages["jax ResNet-19"]["status"] == "failed"
    assert "depth" in stages["jax ResNet-19"]["detail"]
    assert "| tests | failed |" in (tmp_path / "a" / "report.md").read_text()


def test_stages_beyond_the_budget_are_skipped(tmp_path):
    stages = _run(tmp_path / "b", "--budget-s", "20")
    for name in ("tests", "jax ResNet-18"):
        assert stages[name] == {"name": name, "status": "skipped",
                                "detail": "no time left in the budget"}


def test_run_stage_limits_and_failures(tmp_path):
    ok = gpu_check.run_stage("a", [sys.executable, "-c", "print('hi')"], 30, tmp_path / "a.log")
    assert ok["status"] == "ok" and (tmp_path / "a.log").read_text() == "hi\n"
    bad = gpu_check.run_stage("b", [sys.executable, "-c", "raise SystemExit(3)"], 30,
                              tmp_path / "b.log")
    assert bad["status"] == "failed" and bad["rc"] == 3 and "exit code 3" in bad["detail"]
    slow = gpu_check.run_stage("c", [sys.executable, "-c", "import time; time.sleep(60)"], 1,
                               tmp_path / "c.log")
    assert slow["status"] == "timeout" and slow["seconds"] < 30
    assert "1 s limit" in slow["detail"]


def _wheel(folder: Path, name: str, version: str, requires: list[str]) -> None:
    meta = "".join(f"Requires-Dist: {r}\n" for r in requires)
    with zipfile.ZipFile(folder / f"{name}-{version}-py3-none-any.whl", "w") as z:
        z.writestr(f"{name}-{version}.dist-info/METADATA",
                   f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n{meta}")


def test_install_plan_follows_the_wheels_requirements(tmp_path):
    """What is missing is installed with what it needs (markers and extras applied); what
    is present stays; a requirement without a wheel is named."""
    _wheel(tmp_path, "grain", "0.2.19", ["absl-py", "cloudpickle", "array-record>=0.8.1; "
                                         'sys_platform != "win32"', "colorama; "
                                         'platform_system == "Windows"', "pytest; extra == "
                                         '"testing"'])
    _wheel(tmp_path, "cloudpickle", "3.1.3", [])
    present = {"absl-py": "2.0", "jax": "0.11.0"}
    plan = gpu_check.plan_install(["jax", "grain"], present.get,
                                  gpu_check._wheels_by_name(tmp_path))
    assert plan == {"present": {"jax": "0.11.0", "absl-py": "2.0"},
                    "install": ["grain", "cloudpickle"], "unavailable": ["array-record"]}


def test_project_requirements_and_wheel_list_cover_grain():
    reqs = gpu_check.project_requirements()
    assert {"jax", "grain", "pytest", "opencv-python-headless"} <= set(reqs)
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "gpu_check.py"),
                          "wheel-list"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    names = {gpu_check._norm(line.split("==")[0].split(">")[0]) for line in
             out.stdout.split()}
    assert {"grain", "array-record", "cloudpickle", "setuptools"} <= names
    assert not names & (gpu_check.PREINSTALLED | gpu_check.NOT_FETCHED)


def test_measurement_order_and_targets():
    plan = gpu_check.measurement_plan(gpu_check.GPU_PLAN)
    assert plan[:4] == [("infer", 8, "bfloat16"), ("train", 16, "bfloat16"),
                        ("infer", 8, "float32"), ("train", 16, "float32")]
    assert len(plan) == 8
    rows = [{"kind": "infer", "depth": 101, "dtype": "bfloat16", "batch": 8, "ms_per_img": 1.5},
            {"kind": "infer", "depth": 101, "dtype": "float32", "batch": 8, "ms_per_img": 6.0},
            {"kind": "train", "depth": 50, "dtype": "bfloat16", "batch": 16, "img_s": 250.0}]
    torch = [{"depth": 101, "dtype": "bfloat16", "batch": 8, "infer_s": 0.024},
             {"depth": 50, "dtype": "bfloat16", "batch": 16, "train_img_s": 125.0}]
    comp = gpu_check.compare(rows, torch)
    assert [c["jax_speedup"] for c in comp] == [pytest.approx(2.0), None, pytest.approx(2.0)]
    met = [t["met"] for t in gpu_check.targets(rows, comp, {"mode": "gpu"})]
    assert met == [True, False, True, True]


def test_parse_pytest_summary():
    text = ("..F.s\nFAILED tests/test_a.py::test_x - AssertionError: boom\n"
            "ERROR tests/test_b.py - ImportError\n"
            "= 1 failed, 3 passed, 1 skipped, 1 error in 12.34s =\n")
    got = gpu_check.parse_pytest(text)
    assert (got["passed"], got["failed"], got["skipped"], got["errors"]) == (3, 1, 1, 1)
    assert got["failures"] == ["tests/test_a.py::test_x - AssertionError: boom",
                               "tests/test_b.py - ImportError"]


def test_gpu_check_sh_help_and_gitignored_wheelhouse():
    out = subprocess.run(["bash", str(ROOT / "benchmarks" / "gpu_check.sh"), "--help"],
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 0 and "--cpu" in out.stdout and "wheelhouse" in out.stdout
    ignored = subprocess.run(["git", "check-ignore", "-q", "wheelhouse/x.whl"], cwd=ROOT,
                             env={**os.environ, "GIT_DIR": str(ROOT / ".git")})
    assert ignored.returncode == 0
