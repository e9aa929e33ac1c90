"""Run folders are never mixed or lost, configs that would train a wrong model stop at once,
and every expected failure of the front ends is one line with a non-zero exit code."""

from __future__ import annotations

import errno
import json
from pathlib import Path

import pytest
from cli_helpers import one_error_line as _one_error_line

from distinajax import config as config_lib
from distinajax.commands.evaluate import evaluate_main
from distinajax.commands.train import train_main
from distinajax.config import ConfigError
from distinajax.errors import cli_entry
from distinajax.training.workdir import RunExistsError, prepare_workdir


def _fake_run(folder: Path, cfg) -> Path:
    folder.mkdir(parents=True)
    config_lib.save(cfg, folder / "config.json")
    (folder / "metrics.jsonl").write_text('{"step": 4, "train/loss": 1.0}\n')
    (folder / "checkpoints").mkdir()
    return folder


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


@pytest.fixture
def tiny_preset(tiny_config, tmp_path) -> Path:
    config_lib.save(tiny_config, tmp_path / "tiny.json")
    path = tmp_path / "tiny_preset.py"
    path.write_text("from distinajax import config as c\n"
                    f"def get_config():\n    return c.load({str(tmp_path / 'tiny.json')!r})\n")
    return path


def test_new_run_into_a_run_folder_is_refused_and_nothing_changes(tiny_config, tiny_preset,
                                                                   tmp_path, capsys):
    run = _fake_run(tmp_path / "run", tiny_config)
    before = _snapshot(run)
    code = train_main(["--config", str(tiny_preset), "--workdir", str(run), "--no-eval"])
    line = _one_error_line(capsys)
    assert code == 2 and "--resume" in line and "--overwrite" in line and str(run) in line
    assert _snapshot(run) == before


def test_overwrite_moves_the_old_run_aside_intact(tiny_config, tmp_path):
    run = _fake_run(tmp_path / "run", tiny_config)
    before = _snapshot(run)
    with pytest.raises(RunExistsError):
        prepare_workdir(run, tiny_config, resume=False, overwrite=False, log=lambda s: None)
    prepare_workdir(run, tiny_config, resume=False, overwrite=True, log=lambda s: None)
    aside = [p for p in tmp_path.iterdir() if p.name.startswith("run.replaced-")]
    assert len(aside) == 1 and _snapshot(aside[0]) == before
    assert list(run.iterdir()) == []  # the folder stays for the new run (and its lock)


def test_resume_of_a_folder_without_a_run_fails_and_creates_nothing(tmp_path, capsys):
    typo = tmp_path / "runs" / "quickstrat"
    code = train_main(["--workdir", str(typo), "--resume"])
    line = _one_error_line(capsys)
    assert code == 2 and "holds no run" in line and not typo.exists()


def test_resume_with_a_different_config_names_the_fields(tiny_config, tiny_preset, tmp_path,
                                                          capsys):
    run = _fake_run(tmp_path / "run", tiny_config)
    code = train_main(["--workdir", str(run), "--resume", "--config", str(tiny_preset),
                       "--set", "optim.learning_rate=0.5", "--set", "model.depth=34"])
    line = _one_error_line(capsys)
    assert code == 2 and "optim.learning_rate" in line and "model.depth" in line
    code = train_main(["--workdir", str(run), "--resume", "--config", "quickstart"])
    line = _one_error_line(capsys)
    assert code == 2 and "name" in line
    # the iterator state is per worker: another worker count cannot restore it
    code = train_main(["--workdir", str(run), "--resume", "--config", str(tiny_preset),
                       "--set", "data.workers=2"])
    line = _one_error_line(capsys)
    assert code == 2 and "data.workers" in line
    # fields documented as safe are applied
    longer = config_lib.replace(tiny_config, train={"epochs": 7})
    got = prepare_workdir(run, longer, resume=True, overwrite=False, log=lambda s: None)
    assert got.train.epochs == 7
    # a config.json of an earlier version, with the compiler choices that are runtime flags
    # now (--xla-scheduler, --xla-ynnpack): it resumes, the fields dropped
    old = json.loads((run / "config.json").read_text())
    old["train"].update(xla_scheduler="auto", xla_ynnpack="auto")
    (run / "config.json").write_text(json.dumps(old))
    assert prepare_workdir(run, tiny_config, resume=True, overwrite=False,
                           log=lambda s: None) == tiny_config
    assert prepare_workdir(run, None, resume=True, overwrite=False,
                           log=lambda s: None) == tiny_config


def test_frozen_norm_without_weights_stops_before_any_work(tmp_path, capsys):
    run = tmp_path / "run"
    code = train_main(["--config", "distinanet", "--data", str(tmp_path / "kitti"),
                       "--set", "model.backbone_weights=", "--workdir", str(run)])
    line = _one_error_line(capsys)
    assert code == 2 and "model.backbone_weights=imagenet" in line and "model.norm=group" in line
    assert not run.exists()


def test_class_count_must_match_the_class_list(tiny_config):
    cfg = config_lib.replace(tiny_config, model={"num_classes": 3})
    with pytest.raises(ConfigError, match="data.classes"):
        config_lib.validate_for_training(cfg)


# ---------------------------------------------------------------------------------------------
# model.num_classes given against the class list (kept apart from the tests at the end)


def test_num_classes_given_against_the_class_list_is_refused(tiny_config, tmp_path, capsys):
    """`--set model.num_classes=3` with 8 classes was silently replaced by 8 (and trained);
    a class count given on the command line or in code must agree with the class list."""
    from distinajax.data.datasets import classes_from_data
    from distinajax.training.loop import train_and_evaluate

    code = train_main(["--config", "tiny", "--set", "model.num_classes=3", "--print-config"])
    line = _one_error_line(capsys)
    assert code == 2 and "model.num_classes=3" in line and "8 names" in line
    # given explicitly, even as the default's value, against a list of 2
    code = train_main(["--config", "tiny", "--set", "data.classes=Car,Pedestrian",
                       "--set", "model.num_classes=8", "--print-config"])
    assert code == 2 and "model.num_classes=8" in _one_error_line(capsys)
    # not given: it follows the class list, as before
    assert train_main(["--config", "tiny", "--set", "data.classes=Car,Pedestrian",
                       "--print-config"]) == 0
    assert json.loads(capsys.readouterr().out)["model"]["num_classes"] == 2
    assert train_main(["--config", "tiny", "--set", "data.classes=Car,Pedestrian",
                       "--set", "model.num_classes=2", "--print-config"]) == 0
    capsys.readouterr()
    # library use: refused before any data is read or a folder is marked as a run
    wrong = config_lib.replace(tiny_config, model={"num_classes": 3})
    with pytest.raises(ConfigError, match=r"model.num_classes=3 .*8 names"):
        classes_from_data(wrong)
    with pytest.raises(ConfigError, match=r"model.num_classes=3"):
        train_and_evaluate(wrong, tmp_path / "run")
    assert not (tmp_path / "run" / "config.json").exists()
    # a run's config.json (num_classes resolved) loads and resumes with --set unchanged
    two = classes_from_data(config_lib.replace(tiny_config, data={"classes": ("Car", "Van")}))
    assert two.model.num_classes == 2 and classes_from_data(two) == two
    run = _fake_run(tmp_path / "two", two)
    assert train_main(["--workdir", str(run), "--resume", "--set", "train.epochs=7",
                       "--print-config"]) == 0
    assert json.loads(capsys.readouterr().out)["model"]["num_classes"] == 2
    assert classes_from_data(tiny_config) == tiny_config  # a preset that does not set it


@pytest.mark.parametrize("override", [
    "optim.learning_rate=0", "optim.learning_rate=-1e-4", "train.batch_size=0",
    "train.epochs=0", "train.patience=-1", "optim.clip_norm=-0.1", "eval.nms_iou=1.5",
    "eval.score_threshold=-0.1", "eval.batch_size=0", "data.canvas=16,512",
    "data.hflip_prob=2", "anchors.size_factor=0", "loss.huber_delta=0",
    "loss.focal_alpha=1.5", "train.early_stop_metric=val/maee", "train.log_every=0",
])
def test_out_of_range_values_fail_at_config_time(override):
    field = override.split("=")[0]
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        config_lib.apply_overrides(config_lib.load_preset("tiny"), [override])


def test_early_stop_mode_follows_the_metric():
    assert config_lib.metric_mode("val/mAP") == "max"
    assert config_lib.metric_mode("val/protocol_mae") == "min"
    assert config_lib.metric_mode("val/mAP", "min") == "min"
    assert config_lib.TrainConfig().early_stop_metric == "val/mAP"  # uses no ground truth


def test_damaged_or_missing_run_files_are_one_line(tiny_config, tmp_path, capsys):
    run = _fake_run(tmp_path / "run", tiny_config)
    assert evaluate_main(["--workdir", str(run)]) == 1
    assert "no checkpoint" in _one_error_line(capsys)
    (run / "config.json").write_text('{"model": {"depth": 18,')
    assert evaluate_main(["--workdir", str(run)]) == 2
    line = _one_error_line(capsys)
    assert "config.json" in line and "not a readable config" in line
    assert train_main(["--workdir", str(run), "--resume"]) == 2
    assert "config.json" in _one_error_line(capsys)
    assert evaluate_main(["--workdir", str(tmp_path / "nope")]) == 2
    assert "nope" in _one_error_line(capsys)


def test_disk_full_and_read_only_are_one_line_and_bugs_keep_their_traceback(capsys):
    @cli_entry("tool")
    def full(argv):
        raise OSError(errno.ENOSPC, "No space left on device", "/runs/x/checkpoints")

    @cli_entry("tool")
    def readonly(argv):
        raise OSError(errno.EROFS, "Read-only file system", "/runs/x/config.json")

    @cli_entry("tool")
    def bug(argv):
        raise KeyError("a bug")

    assert full([]) == 1
    line = _one_error_line(capsys)
    assert "/runs/x/checkpoints" in line and "free space" in line
    assert readonly([]) == 1
    assert "writable" in _one_error_line(capsys)
    with pytest.raises(KeyError):
        bug([])


def test_print_config_of_a_run(tiny_config, tmp_path, capsys):
    run = _fake_run(tmp_path / "run", tiny_config)
    assert train_main(["--workdir", str(run), "--resume", "--print-config"]) == 0
    assert config_lib.from_dict(json.loads(capsys.readouterr().out)) == tiny_config


def test_a_start_that_fails_on_the_config_can_simply_be_rerun(tiny_preset, tmp_path, capsys):
    run = tmp_path / "run"
    args = ["--config", str(tiny_preset), "--workdir", str(run), "--no-eval"]
    code = train_main([*args, "--set", "loss.distance_loss=no_such_module:silog"])
    line = _one_error_line(capsys)
    assert code == 2 and "loss.distance_loss" in line and "cannot be imported" in line
    assert not (run / "config.json").exists()  # not a run: the corrected command may start
    code = train_main([*args, "--set", "loss.distance_loss=no_such_module:silog"])
    assert code == 2 and "holds a run" not in _one_error_line(capsys)


def test_paper_preset_defaults_to_imagenet_and_refuses_it_with_group_norm(tmp_path, capsys):
    cfg = config_lib.load_preset("distinanet")
    assert cfg.model.backbone_weights == "imagenet" and cfg.model.norm == "frozen"
    code = train_main(["--config", "distinanet", "--data", str(tmp_path / "kitti"),
                       "--set", "model.norm=group", "--workdir", str(tmp_path / "run")])
    line = _one_error_line(capsys)
    assert code == 2 and "model.norm=group" in line and "model.backbone_weights=" in line


def test_resume_set_applies_to_the_runs_own_config(tiny_config, tmp_path, capsys):
    """`--resume --set train.epochs=N` (README) changes the run's own config.json, whatever
    preset made it; before, the --set went onto quickstart's config, which differs from a
    tiny or paper run in dozens of fields, and the resume was refused."""
    run = _fake_run(tmp_path / "run", tiny_config)
    code = train_main(["--workdir", str(run), "--resume", "--set", "train.epochs=7",
                       "--print-config"])
    shown = json.loads(capsys.readouterr().out)
    assert code == 0
    want = config_lib.to_dict(config_lib.replace(tiny_config, train={"epochs": 7}))
    assert shown == json.loads(json.dumps(want))
    got = prepare_workdir(run, config_lib.from_dict(shown), resume=True, overwrite=False,
                          log=lambda s: None)
    assert got.train.epochs == 7


@pytest.mark.parametrize("item", ["anchors.size_factor=2.0", "data.canvas=64,128",
                                  "data.min_side=100", "model.depth=34", "train.seed=3"])
def test_evaluate_refuses_set_of_what_the_model_was_trained_with(tiny_config, tmp_path,
                                                                  capsys, item):
    """evaluate.py --set of an anchor, resize, model or split-seed field restores fine and
    then gives wrong boxes and distances: refused in one line naming the field; eval.* and
    where the data is stay allowed."""
    run = _fake_run(tmp_path / "run", tiny_config)
    code = evaluate_main(["--workdir", str(run), "--set", item])
    line = _one_error_line(capsys)
    assert code == 2 and item.split("=")[0] in line and "train a new run" in line
    config_lib.check_eval_overrides(["eval.score_threshold=0.3", "data.root=/x",
                                     "data.split_dir=/y", "model.conv_impl=xla"])
