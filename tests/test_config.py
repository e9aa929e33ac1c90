"""Configs: presets, overrides coerced to field types, clear errors, round trip."""

from __future__ import annotations

import dataclasses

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
    """From another working directory, presets come through importlib (`configs` is a
    package of the distribution), so a non-editable `pip install .` has them too."""
    import subprocess
    import sys

    code = ("from distinajax.config import load_preset, known_presets\n"
            "import configs\n"
            "print(sorted(known_presets())[:2], load_preset('tiny').name, configs.__name__)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=tmp_path, timeout=60)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "tiny configs" in out.stdout and "distinanet" in out.stdout
    with pytest.raises(config_lib.ConfigError, match="known presets"):
        config_lib.load_preset("no_such_preset")
