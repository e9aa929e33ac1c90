"""train.py's closing summary: printed at the end of a run, naming files that exist and
commands that run."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

from conftest import FULL_WIDTH

from distinajax import config as config_lib
from distinajax.training.closing import closing_summary


def test_train_py_ends_with_a_summary_whose_files_exist(tiny_synthetic_root, tmp_path, capsys):
    from distinajax.commands.train import train_main

    run = tmp_path / "run"
    code = train_main(["--config", "tiny", "--workdir", str(run),
                       "--set", f"data.root={tiny_synthetic_root}", "--set", "train.max_steps=2",
                       "--set", "train.eval_every_steps=2",  # full width: see FULL_WIDTH
                       *(f"--set=model.{k}={v}" for k, v in FULL_WIDTH.items())])  # fmt: skip
    out = capsys.readouterr().out
    assert code == 0
    tail = out[out.rindex("Trained ResNet-18"):]
    assert "from scratch" in tail and "generated KITTI-format scenes" in tail
    assert re.search(r"Test \(\d+ frames not used in training\): mAP \d\.\d{3}", tail), tail
    assert re.search(r"distance MAE [\d.]+ m on \d+ matched detections; the pinhole prior .+: "
                     r"[\d.]+ m", tail), tail
    named = [Path(p.rstrip(",")) for p in re.findall(r"(\S+\.(?:png|json))", tail)]
    assert len(named) >= 4, tail
    for path in named:
        assert path.is_file(), f"the summary names {path}, which does not exist"
    examples = run / "eval_test" / "examples"
    assert sorted(examples.glob("*.png")), "no painted test frames"
    assert f"{examples}/" in tail
    nxt = tail[tail.index("Next:"):].splitlines()[1:4]
    assert [shlex.split(c)[:2] for c in nxt] == [
        ["python", "evaluate.py"], ["python", "predict.py"], ["python", "train.py"]]
    assert f"--workdir {run}" in nxt[0] and f"--workdir {run}" in nxt[1]


def test_summary_without_test_evaluation_says_so(tmp_path):
    cfg = config_lib.load_preset("quickstart")
    text = closing_summary(cfg, tmp_path, {"steps": 5, "best": {"best": 0.5, "best_step": 4}},
                           None, 75.0)
    assert "skipped (--no-eval)" in text and "1 min 15 s" in text
    assert "Car, Pedestrian, Cyclist" in text and "kept step 4" in text


def test_summary_of_a_run_tested_on_its_training_frames_says_so(tmp_path):
    cfg = config_lib.load_preset("quickstart")
    results = {"mAP": 0.9, "per_class": {}, "run": {"frames": 30},
               "split_overlap": {"note": "note: the train split also holds ..."}}
    text = closing_summary(cfg, tmp_path, {"steps": 5, "best": {}}, results)
    assert "30 frames training also used (data.allow_split_overlap)" in text
    assert "not used in training" not in text
