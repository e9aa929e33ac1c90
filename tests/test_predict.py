"""`python -m distinajax.predict` (commands/predict.py) on images and a video, and the input
expansion (inference/media.py); the drawing: test_inference_draw.py."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import jax
import numpy as np
import pytest

from distinajax import config as config_lib
from distinajax.commands.predict import main
from distinajax.inference.media import collect_inputs, kitti_label_path

ROOT = Path(__file__).resolve().parents[1]
KITTI_SAMPLE = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti_sample"
N_IMAGES, N_FRAMES = 3, 5
DET_FIELDS = {"box", "class", "label", "score", "distance", "level"}


def make_run(workdir: Path) -> Path:
    """A run directory holding the tiny model's initial state as its 'best' checkpoint:
    enough for predict (what it paints does not depend on training)."""
    from distinajax.optim import make_optimizer
    from distinajax.runs.checkpoint import Checkpointer
    from distinajax.runs.state import create_train_state

    cfg = config_lib.load_preset("tiny")
    workdir.mkdir(parents=True, exist_ok=True)
    config_lib.save(cfg, workdir / "config.json")
    tx, _ = make_optimizer(cfg.optim, 1)
    _, state = create_train_state(cfg, tx, jax.random.key(0))
    ckpt = Checkpointer(workdir / "checkpoints", metric=cfg.train.early_stop_metric,
                        mode=cfg.train.early_stop_mode)
    try:
        ckpt.save(0, state, {"step": 0}, metrics={cfg.train.early_stop_metric: 1.0})
    finally:
        ckpt.close()
    return workdir


def make_images(root: Path) -> list[Path]:
    """3 KITTI frames from kitti_sample when present, else generated PNGs in the KITTI
    layout (image_2/ + label_2/) of two sizes."""
    if KITTI_SAMPLE.is_dir():
        return sorted((KITTI_SAMPLE / "image_2").glob("*.png"))[:N_IMAGES]
    rng = np.random.default_rng(0)
    (root / "image_2").mkdir(parents=True)
    (root / "label_2").mkdir()
    paths = []
    for i, (h, w) in enumerate([(150, 480), (200, 300), (150, 480)]):
        img = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
        cv2.rectangle(img, (40, 50), (140, 120), (20, 20, 200), cv2.FILLED)
        path = root / "image_2" / f"{i:06d}.png"
        cv2.imwrite(str(path), img)
        (root / "label_2" / f"{i:06d}.txt").write_text(
            "Car 0.00 0 0.0 40.0 50.0 140.0 120.0 1.5 1.6 3.9 1.0 1.6 12.5 0.0\n")
        paths.append(path)
    return paths


def make_video(path: Path) -> Path:
    """N_FRAMES frames, 320 x 120, a square moving right (mp4v)."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 5.0, (320, 120))
    assert writer.isOpened()
    for i in range(N_FRAMES):
        frame = np.full((120, 320, 3), 90, np.uint8)
        cv2.rectangle(frame, (20 + 40 * i, 30), (80 + 40 * i, 90), (30, 180, 30), cv2.FILLED)
        writer.write(frame)
    writer.release()
    return path


@pytest.fixture(scope="module")
def predicted(tmp_path_factory):
    """One predict run over N_IMAGES images and one video (one model compile)."""
    tmp = tmp_path_factory.mktemp("predict")
    run = make_run(tmp / "run")
    images = make_images(tmp / "data")
    video = make_video(tmp / "clip.mp4")
    out = tmp / "out"
    # Score 0: an untrained model scores ~0.01 everywhere, and detections must exist to be
    # painted and logged; max 4 per image keeps the pictures legible.
    rc = main(["--workdir", str(run), *map(str, images), str(video), "--out", str(out),
               "--score", "0", "--max-detections", "4", "--show-gt"])
    lines = (out / "predictions.jsonl").read_text().splitlines()
    return images, video, out, rc, [json.loads(x) for x in lines]


def test_predict_exit_code_and_line_count(predicted):
    _, _, _, rc, records = predicted
    assert rc == 0
    assert len(records) == N_IMAGES + N_FRAMES


def test_predict_image_records(predicted):
    images, _, out, _, records = predicted
    recs = [r for r in records if r["kind"] == "image"]
    assert [r["source"] for r in recs] == [str(p) for p in images]
    for rec, path in zip(recs, images, strict=True):
        src = cv2.imread(str(path))
        assert (rec["height"], rec["width"]) == src.shape[:2] and rec["frame"] == 0
        assert 0 < len(rec["detections"]) <= 4
        scores = [d["score"] for d in rec["detections"]]
        assert scores == sorted(scores, reverse=True)
        for d in rec["detections"]:
            assert set(d) == DET_FIELDS
            x1, y1, x2, y2 = d["box"]  # original pixels, inside the image
            assert 0 <= x1 <= x2 <= rec["width"] and 0 <= y1 <= y2 <= rec["height"]
            assert 3 <= d["level"] <= 7 and isinstance(d["class"], str)
        assert len(rec["ground_truth"]) >= 1  # --show-gt found ../label_2/<id>.txt
        painted = cv2.imread(rec["output"])
        assert Path(rec["output"]).parent == out and painted.shape == src.shape
        assert np.any(painted != src)


def test_predict_video_records_and_output(predicted):
    _, video, out, _, records = predicted
    recs = [r for r in records if r["kind"] == "video"]
    assert [r["frame"] for r in recs] == list(range(N_FRAMES))
    assert all(r["source"] == str(video) for r in recs)
    assert all((r["height"], r["width"]) == (120, 320) for r in recs)
    assert all(set(d) == DET_FIELDS for r in recs for d in r["detections"])
    cap = cv2.VideoCapture(recs[0]["output"])
    frames = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(frame)
    cap.release()
    assert Path(recs[0]["output"]).parent == out and len(frames) == N_FRAMES
    assert frames[0].shape == (120, 320, 3)


def test_predict_again_into_the_same_folder_overwrites_nothing(predicted, capsys):
    images, _, out, _, records = predicted
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    run = Path(records[0]["output"]).parents[1] / "run"
    rc = main(["--workdir", str(run), str(images[0]), "--out", str(out), "--score", "0",
               "--max-detections", "1"])
    assert rc == 0 and "predictions_1.jsonl" in capsys.readouterr().err
    after = {p.name: p.read_bytes() for p in out.iterdir()}
    assert {k: after[k] for k in before} == before  # every earlier output byte-identical
    new = json.loads((out / "predictions_1.jsonl").read_text().splitlines()[0])
    assert new["output"] not in before and Path(new["output"]).exists()


def test_predictions_file_is_whole_after_a_failure_or_ctrl_c(predicted, monkeypatch, capsys):
    """predictions.jsonl is written to a temporary file and renamed: a failure mid-run
    leaves no cut file (and no temporary one); Ctrl-C or SIGTERM keeps the complete records
    so far."""
    import distinajax.commands.predict as predict_mod

    images, _, out, _, records = predicted
    run = Path(records[0]["output"]).parents[1] / "run"
    target = out.parent / "out_fail"

    def one_then(exc, cut: bool):
        def fake(predictor, paths, jsonl, names, **kw):
            jsonl.write(json.dumps({"source": str(paths[0])}) + "\n")
            if cut:  # a crash inside a record (a record is one write: Ctrl-C never cuts it)
                jsonl.write('{"source": "cut mid-')
            raise exc
        return fake

    argv = ["--workdir", str(run), str(images[0]), "--out", str(target), "--score", "0"]
    monkeypatch.setattr(predict_mod, "predict_images", one_then(RuntimeError("a bug"), True))
    with pytest.raises(RuntimeError, match="a bug"):
        main(argv)
    assert not [p for p in target.iterdir() if "jsonl" in p.name]  # nothing cut, no tmp
    monkeypatch.setattr(predict_mod, "predict_images", one_then(KeyboardInterrupt(), False))
    assert main(argv) == 130
    assert "predictions made so far" in capsys.readouterr().err
    files = [p for p in target.iterdir() if "jsonl" in p.name]
    assert [p.name for p in files] == ["predictions.jsonl"]
    assert [json.loads(x) for x in files[0].read_text().splitlines()] == [
        {"source": str(images[0])}]

    def one_then_sigterm(predictor, paths, jsonl, names, **kw):  # kill PID, a scheduler
        jsonl.write(json.dumps({"source": str(paths[0])}) + "\n")
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(30)  # the handler raises here
        raise AssertionError("SIGTERM was not turned into an interrupt")

    monkeypatch.setattr(predict_mod, "predict_images", one_then_sigterm)
    before = signal.getsignal(signal.SIGTERM)
    assert main(argv) == 128 + signal.SIGTERM
    assert "predictions made so far" in capsys.readouterr().err
    assert [json.loads(x) for x in (target / "predictions.jsonl").read_text().splitlines()] \
        == [{"source": str(images[0])}]
    assert signal.getsignal(signal.SIGTERM) is before  # the handler is put back


def test_predict_with_a_damaged_or_missing_run_is_one_line(tmp_path, capsys):
    img = make_images(tmp_path / "data")[0]
    assert main(["--workdir", str(tmp_path / "norun"), str(img), "--out",
                 str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1 and "norun" in err


def test_collect_inputs(tmp_path):
    for name in ("b.png", "a.jpg", "c.mp4", "notes.txt"):
        (tmp_path / name).write_bytes(b"x")
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "d.png").write_bytes(b"x")
    folder = collect_inputs([str(tmp_path)])
    assert [p.name for p in folder] == ["a.jpg", "b.png", "c.mp4"]  # sorted, not recursive
    both = collect_inputs([str(tmp_path / "*.png"), str(tmp_path / "b.png"),
                           str(tmp_path / "**" / "*.png")])
    assert [p.name for p in both] == ["b.png", "d.png"]  # duplicates dropped
    with pytest.raises(FileNotFoundError):
        collect_inputs([str(tmp_path / "missing*.png")])
    with pytest.raises(ValueError):
        collect_inputs([str(tmp_path / "notes.txt")])
    assert kitti_label_path(Path("/r/image_2/000007.png")) == Path("/r/label_2/000007.txt")


def test_main_reports_bad_inputs(tmp_path, capsys):
    assert main(["--workdir", str(tmp_path), str(tmp_path / "nope.png"), "--out",
                 str(tmp_path / "o")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_top_level_wrapper_help():
    res = subprocess.run([sys.executable, str(ROOT / "predict.py"), "--help"],
                         capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert res.returncode == 0 and "--workdir" in res.stdout and "--max-detections" in res.stdout


def test_an_empty_folder_and_symlink_loops_are_named(tmp_path, capsys):
    from distinajax.inference.media import unreadable_image

    empty = tmp_path / "frames"
    empty.mkdir()
    (empty / "notes.txt").write_text("x")
    assert main(["--workdir", str(tmp_path / "norun"), str(empty), "--out",
                 str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"{empty}: no images" in err and ".png" in err
    loop = empty / "a.png"
    loop.symlink_to("a.png")
    assert collect_inputs([str(empty)]) == [loop]  # kept, so that it is reported by name
    assert "symlink loop" in unreadable_image(loop)
    assert main(["--workdir", str(tmp_path / "norun"), str(loop), "--out",
                 str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert f"{loop}: is a symlink loop" in err and "no such file" not in err


def test_runtime_flags_reach_the_compiled_forward(predicted, monkeypatch, tmp_path):
    """--xla-scheduler and --xla-ynnpack (else their environment variables) are what the
    forward pass compiles with: the options builder of distinajax.xla_options sees them."""
    import distinajax.inference.program as program

    seen: list[tuple] = []
    real = program.compiler_options
    monkeypatch.setattr(program, "compiler_options",
                        lambda *a, **k: seen.append(a) or real(*a, **k))
    images, _, _, _, records = predicted
    run = Path(records[0]["output"]).parents[1] / "run"
    argv = ["--workdir", str(run), str(images[0]), "--out", str(tmp_path / "o"), "--score", "0"]
    monkeypatch.setenv("DISTINAJAX_XLA_YNNPACK", "on")
    monkeypatch.delenv("DISTINAJAX_XLA_SCHEDULER", raising=False)
    assert main([*argv, "--xla-scheduler", "default"]) == 0
    assert seen[-1] == ("default", "on", "inference")
    assert main([*argv, "--xla-ynnpack", "auto"]) == 0  # the flag over the environment
    assert seen[-1] == ("auto", "auto", "inference")


def test_a_run_of_an_earlier_version_still_predicts(predicted, tmp_path, caplog):
    """A config.json with the compiler choices that are flags now (train.xla_*) restores:
    the fields are dropped, and one log line names the flag that keeps a non-default one."""
    images, _, _, _, records = predicted
    run = shutil.copytree(Path(records[0]["output"]).parents[1] / "run", tmp_path / "old")
    cfg = json.loads((run / "config.json").read_text())
    cfg["train"].update(xla_scheduler="default", xla_ynnpack="auto")
    (run / "config.json").write_text(json.dumps(cfg))
    with caplog.at_level("WARNING", logger="distinajax.runtime"):
        assert main(["--workdir", str(run), str(images[0]), "--out", str(tmp_path / "o"),
                     "--score", "0"]) == 0
    notes = [r.getMessage() for r in caplog.records if "xla_scheduler" in r.getMessage()]
    assert len(notes) == 1 and "--xla-scheduler default" in notes[0], notes
