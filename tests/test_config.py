"""Configs: presets, overrides coerced to field types, clear errors, round trip."""

from __future__ import annotations

import dataclasses
import typing
from pathlib import Path

import pytest

from distinajax import config as config_lib
from distinajax import losses
from distinajax.config import ConfigError


def test_presets_load_and_round_trip(tmp_path):
    for name in ("tiny", "quickstart", "distinanet", "distinanet_bboxext"):
        cfg = config_lib.load_preset(name)
        path = tmp_path / f"{name}.json"
        config_lib.save(cfg, path)
        assert config_lib.load(path) == cfg
    assert config_lib.load_preset("distinanet_bboxext").model.variant == "bboxext"
    paper = config_lib.load_preset("distinanet")
    assert (paper.model.depth, paper.model.distance_head, paper.loss.distance_loss) == (
        101, "bottleneck", "huber")
    assert (paper.optim.learning_rate, paper.train.batch_size, paper.train.epochs,
            paper.train.patience) == (5e-5, 1, 200, 20)


def test_unknown_preset_lists_known():
    with pytest.raises(ConfigError, match="known presets"):
        config_lib.load_preset("nope")


def test_overrides_are_coerced_to_field_types():
    cfg = config_lib.apply_overrides(config_lib.Config(), [
        "model.depth=50", "model.levels=3,4,5", "optim.learning_rate=2e-4",
        "train.skip_nonfinite=true", "data.canvas=(160, 512)", "loss.distance_loss=l1",
        "data.class_map=Van:Car,Misc:ignore",
    ])
    assert cfg.model.depth == 50
    assert cfg.model.levels == (3, 4, 5)
    assert cfg.optim.learning_rate == pytest.approx(2e-4)
    assert cfg.train.skip_nonfinite is True
    assert cfg.data.canvas == (160, 512)
    assert cfg.data.class_map == (("Van", "Car"), ("Misc", "ignore"))


@pytest.mark.parametrize("override, message", [
    ("model.depth=19", r"choose one of \[18, 34, 50, 101, 152\]"),
    ("model.distance_head=big", "bottleneck"),
    ("model.colour=red", "unknown key 'colour'.*valid"),
    ("modle.depth=18", "unknown config section 'modle'"),
    ("train.batch_size=two", "expected int"),
    ("train.progress=maybe", "expected a boolean"),
    ("model.levels=2,3", "each level must be one of"),
    ("data.canvas=100,320", "multiples of 32"),
    ("loss.distance_loss=l3", "huber"),
    ("depth=18", "section.key=value"),
])
def test_bad_overrides_fail_with_the_valid_choices(override, message):
    with pytest.raises(ConfigError, match=message):
        config_lib.apply_overrides(config_lib.Config(), [override])


def test_distance_loss_names_match_registry():
    assert sorted(config_lib.DISTANCE_LOSS_NAMES) == sorted(losses.DISTANCE_LOSSES)


def test_config_is_frozen():
    cfg = config_lib.Config()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.model.depth = 50  # type: ignore[misc]


def test_optional_fields_from_the_command_line():
    cfg = config_lib.apply_overrides(config_lib.Config(), ["train.init_seed=17"])
    assert cfg.train.init_seed == 17 and cfg.train.seed == 16
    assert config_lib.apply_overrides(cfg, ["train.init_seed=none"]).train.init_seed is None
    with pytest.raises(config_lib.ConfigError, match="train.init_seed='x': expected int"):
        config_lib.apply_overrides(cfg, ["train.init_seed=x"])


def test_replace_stores_ints_given_for_floats_as_floats():
    cfg = config_lib.replace(config_lib.Config(), loss={"distance_weight": 1},
                             data={"canvas": [128, 416]})
    assert type(cfg.loss.distance_weight) is float and cfg.data.canvas == (128, 416)
    assert cfg == config_lib.replace(config_lib.Config(), loss={"distance_weight": 1.0},
                                     data={"canvas": (128, 416)})


def test_presets_load_from_the_installed_package_not_the_checkout_layout(tmp_path):
    """From another working directory, presets come through importlib (the checkout's
    configs/ is the distribution's subpackage distinajax.configs), so a non-editable
    `pip install .` has them too, and no top-level `configs` package is installed."""
    import subprocess
    import sys

    code = ("from distinajax.config import load_preset, known_presets\n"
            "import distinajax.configs as presets\n"
            "import importlib.util\n"
            "spec = importlib.util.find_spec('configs')\n"
            "print(sorted(known_presets())[:2], load_preset('tiny').name, presets.__name__)\n"
            "print(spec.origin if spec else None)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=tmp_path, timeout=60)
    assert out.returncode == 0, out.stderr[-2000:]
    first, origin = out.stdout.strip().splitlines()
    assert "tiny distinajax.configs" in first and "distinanet" in first
    # a checkout on PYTHONPATH (benchmarks/gpu_check.sh) may show its folder; an install never
    assert origin == "None" or not {"site-packages", "dist-packages"} & set(Path(origin).parts)


def test_the_package_list_names_every_package_folder():
    """pyproject.toml lists the packages by hand (configs/ maps to distinajax.configs):
    a new subpackage missing there would be missing from a plain install."""
    import tomllib

    root = Path(__file__).resolve().parents[1]
    listed = set(tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]
                 ["packages"])
    found = {".".join(p.parent.relative_to(root).parts)
             for p in (root / "distinajax").rglob("__init__.py")}
    found |= {"distinajax." + ".".join(p.parent.relative_to(root).parts)
              for p in (root / "configs").rglob("__init__.py")}
    assert listed == found
    with pytest.raises(config_lib.ConfigError, match="known presets"):
        config_lib.load_preset("no_such_preset")


# ---------------------------------------------------------------------------------------------
# Config files given by path, non-finite numbers, --data of a CSV file


def _train_error(capsys, argv: list[str]) -> tuple[int, str]:
    """train.py's exit code and its one stderr line (no traceback)."""
    from distinajax.commands.train import train_main

    code = train_main(argv)
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert "Traceback" not in err and len(lines) == 1, err
    return code, lines[0]


def test_config_file_with_a_syntax_error_is_one_line_naming_file_and_line(tmp_path, capsys):
    path = tmp_path / "mine.py"
    path.write_text("from distinajax.config import Config\n\ndef get_config(:\n    return 1\n")
    with pytest.raises(ConfigError, match=rf"^{path}:3: syntax error \(.+\)"):
        config_lib.load_preset(str(path))
    code, line = _train_error(capsys, ["--config", str(path), "--print-config"])
    assert code == 2 and f"{path}:3: syntax error" in line


def test_config_file_that_raises_names_the_file_line_and_exception(tmp_path, capsys):
    path = tmp_path / "mine.py"
    path.write_text("import os\nvalue = undefined_name + 1\n")
    with pytest.raises(ConfigError, match=rf"^{path}:2: .*NameError.*undefined_name"):
        config_lib.load_preset(str(path))
    # raised inside get_config(): the line in the user's file, not in distinajax
    path.write_text("from distinajax import config as c\n\n"
                    "def get_config():\n    return c.replace(c.Config(), model={'colour': 1})\n")
    with pytest.raises(ConfigError, match=rf"^{path}:4: .*unknown key.*colour"):
        config_lib.load_preset(str(path))
    code, line = _train_error(capsys, ["--config", str(path), "--print-config"])
    assert code == 2 and f"{path}:4" in line and "colour" in line


def test_get_config_returning_something_else_names_what_it_returned(tmp_path, capsys):
    path = tmp_path / "mine.py"
    path.write_text("def get_config():\n    return 42\n")
    with pytest.raises(ConfigError, match=rf"{path}: get_config\(\) returned int 42, not a "
                                          "distinajax.config.Config"):
        config_lib.load_preset(str(path))
    path.write_text("def get_config():\n    return {'model': 'x' * 500}\n")
    with pytest.raises(ConfigError, match=r"returned dict \{'model': 'x") as info:
        config_lib.load_preset(str(path))
    assert len(str(info.value)) < 300  # the repr is shortened
    code, line = _train_error(capsys, ["--config", str(path), "--print-config"])
    assert code == 2 and "get_config() returned dict" in line


def _float_fields() -> list[str]:
    """section.key of every float-valued field (scalars and tuples of floats)."""
    out = []
    for section in config_lib.SECTIONS:
        cls = type(getattr(config_lib.Config(), section))
        for key, hint in typing.get_type_hints(cls).items():
            if hint is float or float in typing.get_args(hint):
                out.append(f"{section}.{key}")
    return out


@pytest.mark.parametrize("field", _float_fields())
@pytest.mark.parametrize("value", ["inf", "-inf", "nan"])
def test_non_finite_values_are_refused_in_every_float_field(field, value):
    hint = typing.get_type_hints(type(getattr(config_lib.Config(), field.split(".")[0])))[
        field.split(".")[1]]
    args = typing.get_args(hint)
    text = value if hint is float or type(None) in args else ",".join(
        [value] * (2 if args[-1] is not Ellipsis else 1))
    with pytest.raises(ConfigError, match=rf"^{field.replace('.', '[.]')}=.*(finite|range)"):
        config_lib.apply_overrides(config_lib.Config(), [f"{field}={text}"])


def test_optim_learning_rate_inf_is_refused():
    assert "optim.learning_rate" in _float_fields() and "data.scale_jitter" in _float_fields()
    with pytest.raises(ConfigError, match=r"optim.learning_rate=inf is not a finite number"):
        config_lib.apply_overrides(config_lib.Config(), ["optim.learning_rate=inf"])
    with pytest.raises(ConfigError, match=r"anchors.ratios=.* is not a finite number"):
        config_lib.replace(config_lib.Config(), anchors={"ratios": (1.0, float("inf"))})


def test_data_of_a_csv_file_reads_it_as_csv(tmp_path):
    ann = tmp_path / "ann.CSV"
    cfg = config_lib.with_data_root(config_lib.load_preset("tiny"), str(ann))
    assert (cfg.data.dataset, cfg.data.root) == ("csv", str(ann))
    kitti = config_lib.with_data_root(config_lib.load_preset("tiny"), str(tmp_path))
    assert (kitti.data.dataset, kitti.data.root) == ("kitti", str(tmp_path))
    csv_cfg = config_lib.replace(config_lib.Config(), data={"dataset": "csv"})
    assert config_lib.with_data_root(csv_cfg, str(tmp_path)).data.dataset == "csv"


def test_train_data_of_a_csv_file_uses_its_class_list(tmp_path, capsys):
    import json

    from distinajax.commands.train import train_main

    (tmp_path / "c.csv").write_text("Car,0\nCyclist,1\n")
    assert train_main(["--config", "tiny", "--data", str(tmp_path / "ann.csv"), "--set",
                       f"data.csv_classes={tmp_path / 'c.csv'}", "--print-config"]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert shown["data"]["dataset"] == "csv" and shown["data"]["classes"] == ["Car", "Cyclist"]
    assert shown["model"]["num_classes"] == 2
