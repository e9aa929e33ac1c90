"""The paper's experiments, one row per config: Table I (the two models) and the ablations
of Tables II-V. `python -m distinajax.sweep TABLE ...` trains and evaluates each row.

Command:  python -m distinajax.sweep table4 --scale quick --out runs/sweeps
          python -m distinajax.sweep table4 --scale paper --data /data/kitti/training \\
              --out runs/sweeps
Expected: at --scale quick, a table in the paper's columns on generated scenes in bounded
time on a CPU (see docs/results.md); at --scale paper, the paper's setting (a GPU job).

Each row is (name, overrides, paper): overrides are {section: {field: value}} applied to the
table's base config; `paper` holds the published numbers we have on record (None where the
paper's value is not recorded here: we never fill a column with a guess).
"""

from __future__ import annotations

from distinajax import config as config_lib

# The paper's best row (Table I, DistinaNet): the only published numbers on record here.
PAPER_DISTINANET = {"mAP": 0.811, "MAE": 0.645, "MRE": 0.030, "RMSE": 1.200, "RMSLE": 0.053,
                    "MIT": 0.037}


def main_base() -> config_lib.Config:
    """Table I: ResNet-101, Bottleneck head, Huber 0.5, Adam 5e-5, batch 1, 200 epochs."""
    return config_lib.load_preset("distinanet")


def ablation_base() -> config_lib.Config:
    """Tables II-V: ResNet-101, batch 1, Adam 1e-5, 200 epochs, BaseConv head, L1 loss."""
    return config_lib.replace(
        config_lib.load_preset("distinanet"), name="ablation",
        model={"distance_head": "base"}, loss={"distance_loss": "l1"},
        optim={"learning_rate": 1e-5},
    )


TABLES: dict[str, dict] = {
    "table1": {
        "title": "Table I: DistinaNet vs DistinaNet-BBoxExt",
        "base": main_base,
        "rows": [
            ("DistinaNet", {}, PAPER_DISTINANET),
            ("DistinaNet-BBoxExt", {"model": {"variant": "bboxext"}}, None),
        ],
        "mit": True,
    },
    "table2": {
        "title": "Table II: distance loss weight gamma",
        "base": ablation_base,
        "rows": [(f"gamma={g:g}", {"loss": {"distance_weight": g}}, None)
                 for g in (100, 10, 1, 0.1, 0.01, 0)],
    },
    "table3": {
        "title": "Table III: FPN levels",
        "base": ablation_base,
        "rows": [
            ("P3-P7", {"model": {"levels": (3, 4, 5, 6, 7)}}, None),
            ("P3-P5", {"model": {"levels": (3, 4, 5)}}, None),
            ("P5-P7", {"model": {"levels": (5, 6, 7)}}, None),
            ("P3+P7", {"model": {"levels": (3, 7)}}, None),
        ],
    },
    "table4": {
        "title": "Table IV: distance heads",
        "base": ablation_base,
        "rows": [(name, {"model": {"distance_head": head}}, None) for name, head in (
            ("BaseConv", "base"), ("DeepConv", "deep"), ("CBAM", "cbam"),
            ("Bottleneck", "bottleneck"), ("DynamicBranching", "dynamicbranching"))],
    },
    "table5": {
        "title": "Table V: distance losses",
        "base": ablation_base,
        "rows": [(name, {"loss": {"distance_loss": loss}}, None) for name, loss in (
            ("L1", "l1"), ("L2", "l2"), ("SmoothL1", "smoothl1"), ("Huber", "huber"),
            ("Log-Cosh", "logcosh"))],
    },
}
