"""The sweep: every paper row is a config with the paper's published numbers attached, the
quick shrink is uniform, finished and identical rows are not trained again, and the table
puts the paper's value beside ours (also when re-rendered from a stored CSV)."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import pytest

from distinajax import config as config_lib
from distinajax.commands import sweep as sweep_command
from distinajax.training import sweep

ROOT = Path(__file__).resolve().parents[1]
# The paper's tables as a CSV, beside the project (like the shared data): ../shared/paper.
PAPER_CSV = ROOT.parent / "shared" / "paper" / "tables.csv"
ROMAN = {"table1": "I", "table2": "II", "table3": "III", "table4": "IV", "table5": "V"}

FAKE = {"mAP": 0.5, "distance": {"pooled": {"MAE": 1.25, "MRE": 0.05, "RMSE": 2.0,
                                            "RMSLE": 0.1, "count": 42}}, "timing": None}


def _paper_module():
    return sweep._tables_module()


def test_paper_values_match_the_shared_tables_csv():
    if not PAPER_CSV.exists():
        pytest.skip(f"the paper's tables not found at {PAPER_CSV} (../shared/paper)")
    with PAPER_CSV.open(newline="") as f:
        published = {(r["table"], r["row"]): {("MIT" if k == "MIT_s" else k): float(v)
                                               for k, v in r.items()
                                               if k not in ("table", "row") and v.strip()}
                     for r in csv.DictReader(f)}
    recorded = {(t, r): v for t, rows in _paper_module().PAPER.items() for r, v in rows.items()}
    assert recorded == published  # every value, no more, no fewer


def test_every_published_row_is_attached_to_a_sweep_row_or_listed():
    module = _paper_module()
    for table, spec in sweep.load_tables().items():
        roman = ROMAN[table]
        attached = [p for _, _, p in spec["rows"] if p is not None]
        attached += spec.get("paper_only", [])
        for p in attached:
            # each attached dict is the paper's row, labelled with where it comes from
            assert p["table"] == roman
            assert {k: v for k, v in p.items() if k not in ("table", "row")} == \
                module.PAPER[roman][p["row"]]
        assert sorted(p["row"] for p in attached) == sorted(module.PAPER[roman]), table


def test_bases_are_the_papers_stated_settings():
    tables = sweep.load_tables()
    base = tables["table4"]["base"]()
    assert (base.model.depth, base.train.batch_size, base.optim.learning_rate,
            base.train.epochs, base.model.distance_head, base.loss.distance_loss) == (
        101, 1, 1e-5, 200, "base", "l1")
    main = tables["table1"]["base"]()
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
    assert rows[0][0] == "SILog" and rows[0][2] is None  # not a row of the paper
    from distinajax.losses import resolve_distance_loss

    fn = resolve_distance_loss(rows[0][1]["loss"]["distance_loss"])
    import jax.numpy as jnp

    assert float(fn(jnp.asarray(20.0), jnp.asarray(10.0))) == float(jnp.log(2.0))


def test_rendering_puts_the_paper_value_beside_ours():
    tables = sweep.load_tables()
    spec = tables["table2"]
    vals = sweep._row_values(FAKE)
    rows = [(n, vals, p) for n, _, p in spec["rows"] if n in ("gamma=1", "gamma=0")]
    md, csv_rows = sweep.render_table(spec, rows, "quick", 60.0)
    assert "| row | mAP | paper mAP | MAE | paper MAE | MRE | paper MRE |" in md
    assert "| gamma=1 | 0.500 | 0.806 | 1.250 | 0.678 | 0.050 | 0.031 |" in md
    # gamma=0 is plain RetinaNet in the paper: no distance values, shown as such
    assert "| gamma=0 | 0.500 | 0.797 | 1.250 | – | 0.050 | – |" in md
    assert csv_rows[2][:5] == ["gamma=0", "0.500", "0.797", "1.250", ""]
    assert "Total wall time: 1.0 min." in md and "Shrunk setting, not the paper's" in md
    # a row whose label differs from the paper's says which paper row it is
    t3 = tables["table3"]
    md3, _ = sweep.render_table(t3, [("P3+P7", vals, t3["rows"][3][2])], "quick", None)
    assert "paper row: FPN 3-7" in md3
    # Table I lists the paper's other methods under the table, with their published values
    t1 = tables["table1"]
    md1, _ = sweep.render_table(t1, [("DistinaNet", vals, t1["rows"][0][2])], "paper", 1.0)
    assert "| DistinaNet | 0.500 | 0.811 | 1.250 | 0.645 |" in md1
    assert "| RRN (Zhang et al. 2020) | – | 1.169 | 0.053 | 1.897 | – | – |" in md1


def _fake_training(monkeypatch) -> list[str]:
    """Replaces training and evaluation by fakes that write FAKE; returns the trained dirs."""
    trained: list[str] = []

    def train(cfg, workdir, resume=False, log=print, **kw):
        trained.append(f"{Path(workdir).parent.name}/{Path(workdir).name}")

    def evaluate(workdir, checkpoint="best", split="test", log=print, **kw):
        (Path(workdir) / "eval_test").mkdir(parents=True, exist_ok=True)
        return dict(FAKE)

    monkeypatch.setattr("distinajax.training.loop.train_and_evaluate", train)
    monkeypatch.setattr("distinajax.evaluation.runner.evaluate_run", evaluate)
    return trained


def test_identical_config_rows_are_trained_once(tmp_path, monkeypatch):
    trained = _fake_training(monkeypatch)
    # The paper's one ablation base experiment under four names (tables.csv README).
    for table, row in (("table4", "BaseConv"), ("table5", "L1"), ("table2", "gamma=1"),
                       ("table3", "P3-P7")):
        md = sweep.run_sweep(table, scale="quick", out=tmp_path, only=[row], log=lambda s: None)
        if table != "table4":
            assert "same config as table4/BaseConv" in md.read_text()
    assert trained == ["table4/BaseConv"]
    # a different config trains; a finished row is not trained again
    sweep.run_sweep("table5", scale="quick", out=tmp_path, only=["L2"], log=lambda s: None)
    sweep.run_sweep("table5", scale="quick", out=tmp_path, only=["L2"], log=lambda s: None)
    assert trained == ["table4/BaseConv", "table5/L2"]
    assert (tmp_path / "table5" / "table5.csv").read_text().count("\n") == 2


def test_unknown_row_names_stop_the_sweep(tmp_path):
    with pytest.raises(SystemExit, match="Basecon not in table4; its rows are BaseConv"):
        sweep.run_sweep("table4", out=tmp_path, only=["Basecon"], log=lambda s: None)


def test_render_from_an_old_csv_fills_the_paper_columns_without_training(tmp_path,
                                                                       monkeypatch):
    _fake_training(monkeypatch)
    old = tmp_path / "table5.csv"  # the layout written before the paper values were on record
    old.write_text(
        "row,mAP,MAE,MRE,RMSE,RMSLE,TPs,paper mAP,paper MAE,paper MRE,paper RMSE,paper RMSLE,"
        "NMS-free MAE,pinhole MAE,wall min,note\n"
        "L1,0.024,2.502,0.212,3.514,0.244,117,n/r,n/r,n/r,n/r,n/r,2.792,3.025,4.5,"
        "same config as table4/BaseConv\n"
        "L2,0.007,2.219,0.203,2.931,0.220,97,n/r,n/r,n/r,n/r,n/r,2.880,2.755,4.2,\n")
    (tmp_path / "table5.md").write_text("# Table V (`--scale quick`)\n\nShrink as it was.\n\n"
                                        "Total wall time: 16.6 min.\n\n| row | mAP |\n")
    md = sweep.render_from_csv("table5", old)
    text = md.read_text()
    assert text.startswith("# Table V (`--scale quick`)\n\nShrink as it was.\n\n"
                           "Total wall time: 16.6 min.\n\n| row | mAP | paper mAP |")
    assert ("| L1 | 0.024 | 0.806 | 2.502 | 0.678 | 0.212 | 0.031 | 3.514 | 1.305 | 0.244 "
            "| 0.056 | 117 | 2.792 | 3.025 | 4.5 | same config as table4/BaseConv |") in text
    assert "| L2 | 0.007 | 0.804 | 2.219 | 0.711 |" in text and "n/r" not in text
    first = (old.read_bytes(), md.read_bytes())
    sweep.render_from_csv("table5", old)  # rendering the new layout again changes nothing
    assert (old.read_bytes(), md.read_bytes()) == first


def test_render_errors_name_the_file_and_line(tmp_path, capsys):
    bad = tmp_path / "t.csv"
    bad.write_text("row,mAP\nL1,0.1\nSILog,0.2\n")
    with pytest.raises(ValueError, match=r"t\.csv:3: row 'SILog' is not a row of table5; "
                                         r"pass --extra FILE"):
        sweep.render_from_csv("table5", bad)
    extra = str(ROOT / "configs" / "experiments" / "user_variant.py")
    assert "| SILog | 0.200 | – |" in sweep.render_from_csv("table5", bad,
                                                           extra=extra).read_text()
    bad.write_text("name,mAP\nL1,0.1\n")
    assert sweep_command.main(["table5", "--render", str(bad)]) == 2
    assert "t.csv:1: no 'row' column" in capsys.readouterr().err
    bad.write_text("row,mAP\nL1,zero\n")
    with pytest.raises(ValueError, match=r"t\.csv:2: mAP: 'zero' is not a number"):
        sweep.render_from_csv("table5", bad)


def test_docs_results_are_rendered_with_the_current_paper_values(tmp_path):
    """docs/results/ is what `--render` makes of its own CSVs (regenerate after a change)."""
    docs = ROOT / "docs" / "results"
    extras = {"replicates": ("table4", "configs/experiments/replicates.py")}
    for csv_path in sorted(docs.glob("*.csv")):
        table, extra = extras.get(csv_path.stem, (csv_path.stem, None))
        copy = tmp_path / csv_path.name
        shutil.copy(csv_path, copy)
        shutil.copy(csv_path.with_suffix(".md"), copy.with_suffix(".md"))
        md = sweep.render_from_csv(table, copy, extra=str(ROOT / extra) if extra else None)
        assert md.read_text() == csv_path.with_suffix(".md").read_text(), csv_path
        assert copy.read_text() == csv_path.read_text(), csv_path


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


def test_fields_added_later_keep_earlier_keys_at_their_default():
    """A row written before a field existed keeps its key while the field is at the value
    every earlier row had; set to anything else, the key changes."""
    import hashlib

    cfg = config_lib.Config()
    data = config_lib.to_dict(cfg)
    data.pop("name")
    for path in sweep.LATER_FIELDS:  # what a row's config held before these fields
        section, field = path.split(".")
        del data[section][field]
    for path in sweep.FORMER_CONFIG_FIELDS:
        section, field = path.split(".")
        data[section][field] = "auto"
    before = hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]
    assert sweep.config_key(cfg) == before
    # the default config's key as the rows written before any of these fields had it
    assert before == "81eb541756f99e1f"
    assert sweep.config_key(config_lib.apply_overrides(
        cfg, ["model.distance_level_factor=2"])) != before


def test_finished_row_results_are_read_back_into_the_table(tmp_path, monkeypatch):
    spec = sweep.load_tables()["table4"]
    for row, _, _ in spec["rows"]:
        d = sweep._row_dir(tmp_path, "table4", row) / "eval_test"
        d.mkdir(parents=True)
        (d / "results.json").write_text(json.dumps(FAKE))
    trained = _fake_training(monkeypatch)
    text = sweep.run_sweep("table4", scale="quick", out=tmp_path, log=lambda s: None).read_text()
    assert trained == []
    assert "| CBAM | 0.500 | 0.788 | 1.250 | 0.817 | 0.050 | 0.037 |" in text
    assert (tmp_path / "table4" / "table4.csv").read_text().count("\n") == 6


def test_a_row_folder_of_another_config_is_moved_aside_not_reused(tmp_path, monkeypatch):
    """Rerunning a row with another config (here --epochs) must not report the earlier run:
    the folder is moved aside whole and the row trains again; the earlier run stays
    findable by its key (rerunning the first config reuses it)."""
    trained = _fake_training(monkeypatch)
    sweep.run_sweep("table4", scale="quick", out=tmp_path, only=["BaseConv"],
                    log=lambda s: None)
    row = sweep._row_dir(tmp_path, "table4", "BaseConv")
    first_key = (row / "row_key.txt").read_text().strip()
    logs: list[str] = []
    sweep.run_sweep("table4", scale="quick", out=tmp_path, only=["BaseConv"], epochs=3,
                    log=logs.append)
    assert trained == ["table4/BaseConv", "table4/BaseConv"]
    aside = row.with_name(f"BaseConv.{first_key}")
    assert (aside / "eval_test").is_dir() and (aside / "row_key.txt").read_text().strip() \
        == first_key
    assert (row / "row_key.txt").read_text().strip() != first_key
    assert any("moved it to" in line and "another config" in line for line in logs)
    md = sweep.run_sweep("table4", scale="quick", out=tmp_path, only=["BaseConv"],
                         log=lambda s: None)
    assert "same config as table4/BaseConv." + first_key in md.read_text()
    assert len(trained) == 2
