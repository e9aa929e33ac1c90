"""The paper's experiments, one row per config: Table I (the two models) and the ablations
of Tables II-V. `python -m distinajax.sweep TABLE ...` trains and evaluates each row.

Command:  python -m distinajax.sweep table4 --scale quick --out runs/sweeps
          python -m distinajax.sweep table4 --scale paper --data /data/kitti/training \\
              --out runs/sweeps
Expected: at --scale quick, a table in the paper's columns on generated scenes in bounded
time on a CPU (see docs/results.md); at --scale paper, the paper's setting (a GPU job).
Either way the paper's published numbers are printed beside ours.

Each row is (name, overrides, paper): overrides are {section: {field: value}} applied to the
table's base config; `paper` is the row's published numbers (`PAPER`, with the paper's
table and row label), or None for a row the paper does not have.
"""

from __future__ import annotations

from distinajax import config as config_lib

PAPER_SOURCE = (
    "the DistinaNet paper, Tables I-V: KITTI test split (20 % of the 7481 labelled frames), "
    "ResNet-101, 8 A100 GPUs, PyTorch 1.13.1, seed 16"
)

# Every published number of Tables I-V, as printed in the paper (source: PAPER_SOURCE).
# A metric missing from a row is a value the paper does not give; we never fill one in.
# MIT: mean inference time per image, seconds. Tables II-V use the ablation setting
# (ablation_base below); their rows gamma=1, FPN 3-4-5-6-7, BaseConv and L1 are one
# experiment, and Table II's gamma=0 is plain RetinaNet (no distance metrics).
PAPER: dict[str, dict[str, dict[str, float]]] = {
    "I": {
        "CNN-ROI (Zhu et al. 2019)": {"MRE": 0.251, "RMSE": 6.870, "RMSLE": 0.314},
        "Dist-YOLO (Vajgl et al. 2022; reproduced)": {
            "MAE": 3.851, "MRE": 0.237, "RMSE": 4.876, "RMSLE": 0.293},
        "CL-CSEN (Ahishali et al. 2021)": {"MRE": 0.193, "RMSE": 4.085, "RMSLE": 0.2604},
        "YOLOv7-CBAM (Afshar et al. 2023)": {"MAE": 1.700, "MRE": 0.170},
        "Dist-YOLO (Vajgl et al. 2022)": {"MAE": 2.570, "MRE": 0.110},
        "Crop-VGG16 (Lai et al. 2020; reimplemented)": {
            "MAE": 1.786, "MRE": 0.096, "RMSE": 2.815, "RMSLE": 0.129},
        "YOLOv8-MLP (reimplemented)": {"MAE": 1.554, "MRE": 0.078, "RMSE": 3.077,
                                       "RMSLE": 0.114},
        "YOLOv8n-DeepSort (Song et al. 2024)": {"MAE": 1.249, "MRE": 0.043, "RMSE": 1.924},
        "RRN (Zhang et al. 2020)": {"MAE": 1.169, "MRE": 0.053, "RMSE": 1.897},
        "DistinaNet-BBoxExt": {"MAE": 0.663, "MRE": 0.030, "RMSE": 1.248, "RMSLE": 0.053},
        "DistinaNet": {"mAP": 0.811, "MAE": 0.645, "MRE": 0.030, "RMSE": 1.200,
                       "RMSLE": 0.053, "MIT": 0.037},
    },
    "II": {
        "gamma=100": {"mAP": 0.774, "MAE": 0.853, "MRE": 0.037, "RMSE": 1.821, "RMSLE": 0.071},
        "gamma=10": {"mAP": 0.811, "MAE": 0.771, "MRE": 0.034, "RMSE": 1.593, "RMSLE": 0.065},
        "gamma=1": {"mAP": 0.806, "MAE": 0.678, "MRE": 0.031, "RMSE": 1.305, "RMSLE": 0.056},
        "gamma=0.1": {"mAP": 0.797, "MAE": 0.682, "MRE": 0.031, "RMSE": 1.293, "RMSLE": 0.050},
        "gamma=0.01": {"mAP": 0.797, "MAE": 0.792, "MRE": 0.037, "RMSE": 1.426,
                       "RMSLE": 0.057},
        "gamma=0": {"mAP": 0.797},
    },
    "III": {
        "FPN 3-4-5-6-7": {"mAP": 0.806, "MAE": 0.678, "MRE": 0.031, "RMSE": 1.305,
                          "RMSLE": 0.056},
        "FPN 3-4-5": {"mAP": 0.800, "MAE": 0.663, "MRE": 0.030, "RMSE": 1.297, "RMSLE": 0.050},
        "FPN 5-6-7": {"mAP": 0.241, "MAE": 0.416, "MRE": 0.045, "RMSE": 0.766, "RMSLE": 0.069},
        "FPN 3-7": {"mAP": 0.497, "MAE": 0.857, "MRE": 0.028, "RMSE": 1.556, "RMSLE": 0.045},
    },
    "IV": {
        "BaseConv": {"mAP": 0.806, "MAE": 0.678, "MRE": 0.031, "RMSE": 1.305, "RMSLE": 0.056,
                     "MIT": 0.038},
        "DeepConv": {"mAP": 0.817, "MAE": 0.680, "MRE": 0.031, "RMSE": 1.337, "RMSLE": 0.057,
                     "MIT": 0.040},
        "CBAM": {"mAP": 0.788, "MAE": 0.817, "MRE": 0.037, "RMSE": 1.592, "RMSLE": 0.065,
                 "MIT": 0.044},
        "Bottleneck": {"mAP": 0.803, "MAE": 0.677, "MRE": 0.030, "RMSE": 1.346,
                       "RMSLE": 0.052, "MIT": 0.037},
        "DynamicBranching": {"mAP": 0.801, "MAE": 0.740, "MRE": 0.034, "RMSE": 1.425,
                             "RMSLE": 0.061, "MIT": 0.037},
    },
    "V": {
        "L1": {"mAP": 0.806, "MAE": 0.678, "MRE": 0.031, "RMSE": 1.305, "RMSLE": 0.056},
        "L2": {"mAP": 0.804, "MAE": 0.711, "MRE": 0.034, "RMSE": 1.310, "RMSLE": 0.061},
        "SmoothL1": {"mAP": 0.800, "MAE": 0.668, "MRE": 0.031, "RMSE": 1.237, "RMSLE": 0.053},
        "Huber": {"mAP": 0.811, "MAE": 0.645, "MRE": 0.030, "RMSE": 1.200, "RMSLE": 0.053},
        "Log-Cosh": {"mAP": 0.808, "MAE": 0.683, "MRE": 0.032, "RMSE": 1.656, "RMSLE": 0.056},
    },
}


def paper(table: str, row: str) -> dict:
    """The published numbers of one row, with where they come from ("table", "row")."""
    return {"table": table, "row": row, **PAPER[table][row]}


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
            ("DistinaNet", {}, paper("I", "DistinaNet")),
            ("DistinaNet-BBoxExt", {"model": {"variant": "bboxext"}},
             paper("I", "DistinaNet-BBoxExt")),
        ],
        # The other methods of Table I: printed under the table, not rerun here.
        "paper_only": [paper("I", r) for r in PAPER["I"]
                       if r not in ("DistinaNet", "DistinaNet-BBoxExt")],
        "mit": True,
    },
    "table2": {
        "title": "Table II: distance loss weight gamma",
        "base": ablation_base,
        "rows": [(f"gamma={g:g}", {"loss": {"distance_weight": g}}, paper("II", f"gamma={g:g}"))
                 for g in (100, 10, 1, 0.1, 0.01, 0)],
        "footnote": "The paper's gamma=0 is plain RetinaNet (no distance metrics); ours keeps "
                    "the distance head, untrained.",
    },
    "table3": {
        "title": "Table III: FPN levels",
        "base": ablation_base,
        "rows": [
            ("P3-P7", {"model": {"levels": (3, 4, 5, 6, 7)}}, paper("III", "FPN 3-4-5-6-7")),
            ("P3-P5", {"model": {"levels": (3, 4, 5)}}, paper("III", "FPN 3-4-5")),
            ("P5-P7", {"model": {"levels": (5, 6, 7)}}, paper("III", "FPN 5-6-7")),
            # The paper's "FPN 3-7" differs from its full range; levels 3 and 7 is one
            # reading (the paper does not say which levels it holds).
            ("P3+P7", {"model": {"levels": (3, 7)}}, paper("III", "FPN 3-7")),
        ],
        "footnote": "The paper's \"FPN 3-7\" is not its full range (that is FPN 3-4-5-6-7) "
                    "and it does not say which levels it holds: P3+P7 is one reading.",
    },
    "table4": {
        "title": "Table IV: distance heads",
        "base": ablation_base,
        "rows": [(name, {"model": {"distance_head": head}}, paper("IV", name))
                 for name, head in (
            ("BaseConv", "base"), ("DeepConv", "deep"), ("CBAM", "cbam"),
            ("Bottleneck", "bottleneck"), ("DynamicBranching", "dynamicbranching"))],
        "mit": True,
    },
    "table5": {
        "title": "Table V: distance losses",
        "base": ablation_base,
        "rows": [(name, {"loss": {"distance_loss": loss}}, paper("V", name))
                 for name, loss in (
            ("L1", "l1"), ("L2", "l2"), ("SmoothL1", "smoothl1"), ("Huber", "huber"),
            ("Log-Cosh", "logcosh"))],
    },
}
