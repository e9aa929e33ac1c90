"""The command lines share their arguments (distinajax.commands.common): --config, --set,
--workdir, --data and --checkpoint read, help and fail the same way in every command, and
the runtime choices (distinajax.runtime) are flags and environment variables, not config
fields: an earlier version's config.json with them still loads, and `--set` of one names
the flag that replaced it."""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import pytest
from cli_helpers import one_error_line as _one_error_line

from distinajax import config as config_lib
from distinajax import runtime as runtime_lib
from distinajax.commands import common
from distinajax.commands.convert import _export_parser, _import_parser
from distinajax.commands.data import _parser as data_parser
from distinajax.commands.data import main as data_main
from distinajax.commands.evaluate import build_parser as evaluate_parser
from distinajax.commands.evaluate import evaluate_main
from distinajax.commands.predict import build_parser as predict_parser
from distinajax.commands.sweep import build_parser as sweep_parser
from distinajax.commands.train import build_parser as train_parser
from distinajax.commands.train import train_main
from distinajax.runtime import RuntimeOptionError, RuntimeOptions


def _actions(parser: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    """Option string -> action, subcommands' options under 'SUB --opt'."""
    out = {s: a for a in parser._actions for s in a.option_strings}
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            for name, sub in a.choices.items():
                out.update({f"{name} {s}": b for s, b in _actions(sub).items()})
    return out


def _anchors_parser() -> argparse.ArgumentParser:
    return next(a for a in data_parser()._actions
                if isinstance(a, argparse._SubParsersAction)).choices["anchors"]


PARSERS = {"train.py": train_parser, "evaluate.py": evaluate_parser, "predict": predict_parser,
           "convert": _import_parser, "convert export": _export_parser, "sweep": sweep_parser,
           "data anchors": _anchors_parser}
BASE_HELP = {"--config": common.CONFIG_HELP, "--set": common.SET_HELP,
             "--workdir": common.WORKDIR_HELP, "--data": common.DATA_HELP,
             "--checkpoint": common.CHECKPOINT_HELP}


def test_every_command_reads_a_shared_argument_the_same_way():
    """Each shared option, wherever it appears: the same help text first (a command may add
    a note after it), the same metavar, and --set repeatable into a list ([] when absent)."""
    seen: dict[str, set[str]] = {k: set() for k in BASE_HELP}
    for name, build in PARSERS.items():
        actions = _actions(build())
        for flag, text in BASE_HELP.items():
            if flag not in actions:
                continue
            seen[flag].add(name)
            assert actions[flag].help.startswith(text), (name, flag, actions[flag].help)
            first = _actions(train_parser()).get(flag) or _actions(evaluate_parser())[flag]
            assert actions[flag].metavar == first.metavar, (name, flag)
    assert seen["--set"] >= {"train.py", "evaluate.py", "convert", "convert export",
                             "data anchors"}
    assert seen["--workdir"] >= {"train.py", "evaluate.py", "predict", "convert export"}
    assert seen["--data"] >= {"train.py", "evaluate.py", "sweep"}
    assert seen["--config"] >= {"train.py", "convert", "data anchors"}
    sets = ["--set", "model.depth=34", "--set", "eval.nms=host"]
    train = train_parser().parse_args(sets)
    anchors = _anchors_parser().parse_args(sets)
    assert common.overrides(train) == common.overrides(anchors) == ["model.depth=34",
                                                                     "eval.nms=host"]
    assert common.overrides(train_parser().parse_args([])) == []
    # the same --config and --set give the same config in train.py and convert
    given = ["--config", "tiny", *sets]
    configs = [common.with_data_and_sets(common.preset_config(args, None), args)
               for args in (train_parser().parse_args(given),
                            _import_parser().parse_args(["x.pth", "--out", "o", *given]))]
    assert configs[0] == configs[1] == config_lib.apply_overrides(
        config_lib.load_preset("tiny"), ["model.depth=34", "eval.nms=host"])
    # --data: the same reading in train.py and evaluate.py (config.with_data_root)
    for args in (train_parser().parse_args(["--data", "/k.csv"]),
                 evaluate_parser().parse_args(["--workdir", "r", "--data", "/k.csv"])):
        cfg = common.with_data_and_sets(config_lib.load_preset("tiny"), args)
        assert (cfg.data.dataset, cfg.data.root) == ("csv", "/k.csv")


def test_a_bad_set_is_the_same_error_in_two_commands(capsys):
    """train.py and `python -m distinajax.data anchors` coerce --set through
    distinajax.config: one line each, exit 2, the same message."""
    bad = ["--config", "tiny", "--set", "model.depth=deep"]
    assert train_main([*bad, "--print-config"]) == 2
    train_line = _one_error_line(capsys)
    assert data_main(["anchors", *bad]) == 2
    anchors_line = _one_error_line(capsys)
    message = "model.depth='deep': expected int"
    assert train_line == f"train.py: error: {message}"
    assert anchors_line == f"error: {message}"


def test_runtime_flags_are_the_same_in_every_compiling_command(monkeypatch):
    monkeypatch.delenv("DISTINAJAX_XLA_SCHEDULER", raising=False)
    monkeypatch.delenv("DISTINAJAX_XLA_YNNPACK", raising=False)
    flags = ["--xla-scheduler", "default", "--xla-ynnpack", "on", "--compile-cache", "off"]
    want = RuntimeOptions("default", "on", "off")
    assert common.runtime_options(train_parser().parse_args(flags)) == want
    assert common.runtime_options(evaluate_parser().parse_args(
        ["--workdir", "r", *flags])) == want
    assert common.runtime_options(predict_parser().parse_args(
        ["--workdir", "r", "x.png", "--out", "o", *flags])) == want
    assert common.runtime_options(sweep_parser().parse_args(["table4", *flags])) == want
    default = common.runtime_options(train_parser().parse_args([]))
    assert (default.xla_scheduler, default.xla_ynnpack) == ("auto", "auto")
    help_text = train_parser().format_help()
    for flag, env in (("--xla-scheduler", "DISTINAJAX_XLA_SCHEDULER"),
                      ("--xla-ynnpack", "DISTINAJAX_XLA_YNNPACK"),
                      ("--compile-cache", "JAX_COMPILATION_CACHE_DIR")):
        assert flag in help_text and env in help_text


def test_runtime_choices_flag_over_environment_over_default(tmp_path):
    env = {"DISTINAJAX_XLA_SCHEDULER": "Concurrency", "DISTINAJAX_XLA_YNNPACK": "",
           "JAX_COMPILATION_CACHE_DIR": str(tmp_path / "c")}
    got = RuntimeOptions.resolve(env)
    assert (got.xla_scheduler, got.xla_ynnpack) == ("concurrency", "auto")
    assert got.cache_folder() == tmp_path / "c"
    got = RuntimeOptions.resolve(env, xla_scheduler="memory", compile_cache="off")
    assert got.xla_scheduler == "memory" and got.cache_folder() is None
    assert RuntimeOptions.resolve({}).cache_folder() == runtime_lib.default_compile_cache()
    with pytest.raises(RuntimeOptionError, match=r"^DISTINAJAX_XLA_YNNPACK='yes' is not valid; "
                                                 r"choose one of \['auto', 'on', 'off'\]"):
        RuntimeOptions.resolve({"DISTINAJAX_XLA_YNNPACK": "yes"})
    assert RuntimeOptions("memory", "auto").changed() == {"--xla-scheduler": "memory"}


def test_an_unknown_runtime_choice_stops_before_any_work(tmp_path, capsys):
    for flag in ("--xla-scheduler", "--xla-ynnpack"):
        with pytest.raises(SystemExit) as stop:
            train_main(["--workdir", str(tmp_path / "run"), flag, "fast"])
        assert stop.value.code == 2
        err = capsys.readouterr().err
        assert f"train.py: error: argument {flag}: invalid choice: 'fast'" in err
    assert not (tmp_path / "run").exists()


def test_a_bad_environment_choice_is_one_line(monkeypatch, capsys):
    monkeypatch.setenv("DISTINAJAX_XLA_SCHEDULER", "fast")
    assert train_main(["--config", "tiny", "--print-config"]) == 2
    line = _one_error_line(capsys)
    assert line.startswith("train.py: error: DISTINAJAX_XLA_SCHEDULER='fast' is not valid")


def test_compile_cache_flag_points_jax_at_the_folder(tmp_path):
    import jax

    before = {k: getattr(jax.config, k) for k in (
        "jax_enable_compilation_cache", "jax_compilation_cache_dir",
        "jax_persistent_cache_min_compile_time_secs")}
    try:
        assert RuntimeOptions(compile_cache=str(tmp_path)).enable_compile_cache() == tmp_path
        assert jax.config.jax_compilation_cache_dir == str(tmp_path)
        assert jax.config.jax_enable_compilation_cache is True
        assert RuntimeOptions(compile_cache="off").enable_compile_cache() is None
        assert jax.config.jax_enable_compilation_cache is False
    finally:
        for k, v in before.items():
            jax.config.update(k, v)


# ------------------------------------------------------------ the fields that left the config


@pytest.mark.parametrize("field,flag", [("train.xla_scheduler", "--xla-scheduler"),
                                        ("train.xla_ynnpack", "--xla-ynnpack")])
def test_set_of_a_former_field_names_the_new_flag(field, flag, tmp_path, capsys):
    value = "default" if "scheduler" in field else "off"
    assert train_main(["--config", "tiny", "--set", f"{field}={value}", "--print-config"]) == 2
    line = _one_error_line(capsys)
    assert line.startswith(f"train.py: error: --set {field}={value}: {field} is not a config "
                           "field any more")
    assert f"pass {flag} {value}" in line
    run = tmp_path / "run"
    run.mkdir()
    config_lib.save(config_lib.load_preset("tiny"), run / "config.json")
    assert evaluate_main(["--workdir", str(run), "--set", f"{field}={value}"]) == 2
    line = _one_error_line(capsys)
    assert f"pass {flag} {value}" in line and "train a new run" not in line
    with pytest.raises(config_lib.ConfigError, match=f"pass {flag} VALUE"):
        config_lib.replace(config_lib.Config(), train={field.split(".")[1]: value})


def _old_config_json(path: Path, **train) -> config_lib.Config:
    """A config.json as an earlier version wrote it (train.xla_* fields); -> its config."""
    cfg = config_lib.load_preset("tiny")
    data = config_lib.to_dict(cfg)
    data["train"].update(train)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2, sort_keys=True))
    return cfg


def test_an_earlier_config_json_loads_with_one_line_at_most(tmp_path, caplog):
    defaults = tmp_path / "a" / "config.json"
    cfg = _old_config_json(defaults, xla_scheduler="auto", xla_ynnpack="auto")
    other = tmp_path / "b" / "config.json"
    _old_config_json(other, xla_scheduler="default", xla_ynnpack="on")
    with caplog.at_level(logging.WARNING, logger="distinajax.runtime"):
        assert config_lib.load(defaults) == cfg  # the defaults: nothing changes, nothing said
        assert not caplog.records
        for _ in range(3):  # a resume reads config.json several times: said once
            assert config_lib.load(other) == cfg
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 1 and str(other) in lines[0]
    assert "--xla-scheduler default --xla-ynnpack on" in lines[0]
    assert "xla_scheduler" not in json.dumps(config_lib.to_dict(config_lib.load(other)))


def test_an_earlier_run_resumes_and_prints_its_config(tmp_path, capsys):
    run = tmp_path / "run"
    cfg = _old_config_json(run / "config.json", xla_scheduler="memory", xla_ynnpack="auto")
    assert train_main(["--workdir", str(run), "--resume", "--print-config"]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert config_lib.from_dict(shown) == cfg and "xla_scheduler" not in shown["train"]
    assert train_main(["--workdir", str(run), "--resume", "--set", "train.epochs=3",
                       "--print-config"]) == 0
    assert json.loads(capsys.readouterr().out)["train"]["epochs"] == 3


def test_train_hands_its_runtime_choices_to_the_loop(tmp_path, monkeypatch):
    """train.py's flags reach `train_and_evaluate` (which compiles with them:
    test_xla_options), the environment's where no flag is given."""
    got = {}

    def fake_train(cfg, workdir, resume=False, overwrite=False, runtime=None, **kw):
        got["runtime"] = runtime
        return {"steps": 0, "best": {}, "last_validation": {}}

    monkeypatch.setattr("distinajax.training.loop.train_and_evaluate", fake_train)
    monkeypatch.setenv("DISTINAJAX_XLA_YNNPACK", "on")
    monkeypatch.delenv("DISTINAJAX_XLA_SCHEDULER", raising=False)
    argv = ["--config", "tiny", "--workdir", str(tmp_path / "run"), "--no-eval"]
    assert train_main([*argv, "--xla-scheduler", "concurrency"]) == 0
    assert (got["runtime"].xla_scheduler, got["runtime"].xla_ynnpack) == ("concurrency", "on")
    assert train_main([*argv, "--xla-ynnpack", "auto"]) == 0
    assert (got["runtime"].xla_scheduler, got["runtime"].xla_ynnpack) == ("auto", "auto")
