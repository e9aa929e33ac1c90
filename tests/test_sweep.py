"""The sweep: every paper row is a config, the quick shrink is uniform, finished rows are
skipped, and the table is written in the paper's columns."""

from __future__ import annotations

import json

import pytest

from distinajax import config as config_lib
from distinajax import sweep


def test_tables_hold_every_row_of_the_paper():
    t = sweep.load_tables()
    assert [r[0] for r in t["table1"]["rows"]] == ["DistinaNet", "DistinaNet-BBoxExt"]
    gammas = [r[1]["loss"]["distance_weight"] for r in t["table2"]["rows"]]
    assert gammas == [100, 10, 1, 0.1, 0.01, 0]
    levels = [r[1]["model"]["levels"] for r in t["table3"]["rows"]]
    assert levels == [(3, 4, 5, 6, 7), (3, 4, 5), (5, 6, 7), (3, 7)]
    heads = [r[1]["model"]["distance_head"] for r in t["table4"]["rows"]]
    assert heads == ["base", "deep", "cbam", "bottleneck", "dynamicbranching"]
    losses = [r[1]["loss"]["distance_loss"] for r in t["table5"]["rows"]]
    assert losses == ["l1", "l2", "smoothl1", "huber", "logcosh"]
    base = t["table4"]["base"]()
    assert (base.model.depth, base.train.batch_size, base.optim.learning_rate,
            base.train.epochs, base.model.distance_head, base.loss.distance_loss) == (
        101, 1, 1e-5, 200, "base", "l1")
    main = t["table1"]["base"]()
    assert (main.model.distance_head, main.loss.distance_loss, main.optim.learning_rate) == (
        "bottleneck", "huber", 5e-5)


def test_every_row_builds_a_valid_config_at_both_scales():
    for name, spec in sweep.load_tables().items():
        base = spec["base"]()
        for row, overrides, _ in spec["rows"]:
            paper = sweep.row_config(base, overrides, "paper", "/data/kitti")
            quick = sweep.row_config(base, overrides, "quick", None)
            assert paper.data.root == "/data/kitti" and paper.model.depth == 101, (name, row)
            assert quick.model.depth == 18 and quick.data.dataset == "synthetic", (name, row)
            # the row's own change survives the shrink
            for section, values in overrides.items():
                for k, v in values.items():
                    assert getattr(getattr(quick, section), k) == v, (name, row, k)


def test_user_variant_row_with_a_callable_path():
    rows = sweep.load_extra_rows("configs/experiments/user_variant.py")
    assert rows[0][0] == "SILog"
    from distinajax.losses import resolve_distance_loss

    fn = resolve_distance_loss(rows[0][1]["loss"]["distance_loss"])
    import jax.numpy as jnp

    assert float(fn(jnp.asarray(20.0), jnp.asarray(10.0))) == float(jnp.log(2.0))


def test_finished_rows_are_skipped_and_the_table_is_written(tmp_path, monkeypatch):
    spec = sweep.load_tables()["table4"]
    fake = {"mAP": 0.5, "distance": {"pooled": {"MAE": 1.25, "MRE": 0.05, "RMSE": 2.0,
                                                "RMSLE": 0.1, "count": 42}}, "timing": None}
    for row, _, _ in spec["rows"]:
        d = sweep._row_dir(tmp_path, "table4", row) / "eval_test"
        d.mkdir(parents=True)
        (d / "results.json").write_text(json.dumps(fake))

    def boom(*a, **k):
        raise AssertionError("a finished row must not be trained again")

    monkeypatch.setattr("distinajax.training.loop.train_and_evaluate", boom)
    md = sweep.run_sweep("table4", scale="quick", out=tmp_path, log=lambda s: None)
    text = md.read_text()
    assert "Shrunk setting, not the paper's" in text
    assert "| row | mAP | MAE | MRE | RMSE | RMSLE | TPs |" in text
    assert "| CBAM | 0.500 | 1.250 | 0.050 | 2.000 | 0.100 | 42 |" in text
    assert (tmp_path / "table4" / "table4.csv").read_text().count("\n") == 6

    # Table V's L1 row is Table IV's BaseConv row (the ablation base): reused, not retrained;
    # L2 is a different config and would train.
    t5 = sweep.run_sweep("table5", scale="quick", out=tmp_path, only=["L1"],
                         log=lambda s: None).read_text()
    assert "same config as table4/BaseConv" in t5
    assert "| L1 | 0.500 | 1.250 |" in t5
    with pytest.raises(AssertionError, match="must not be trained"):
        sweep.run_sweep("table5", scale="quick", out=tmp_path, only=["L2"], log=lambda s: None)


def test_config_key_ignores_the_name_only():
    tables = sweep.load_tables()
    t4, t5 = tables["table4"], tables["table5"]
    def key(spec, i, **kw):
        cfg = sweep.row_config(spec["base"](), spec["rows"][i][1], "quick", None, **kw)
        return sweep.config_key(config_lib.replace(cfg, name=spec["rows"][i][0]))
    assert key(t4, 0) == key(t5, 0)  # BaseConv == L1
    t2 = tables["table2"]
    assert t2["rows"][2][0] == "gamma=1" and key(t4, 0) == key(t2, 2)  # an int for a float
    assert key(t4, 0) != key(t4, 1)  # DeepConv
    assert key(t4, 0) != key(t4, 0, epochs=7)
