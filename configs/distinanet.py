"""The paper's main model (Table I): ResNet-101 DistinaNet with the Bottleneck distance head.

Huber distance loss (delta 0.5), Adam lr 5e-5, batch 1, up to 200 epochs with early stopping
(patience 20 validations on validation mAP, `train.early_stop_metric`; the reference has no
early stopping), KITTI at the reference's 320x1024 canvas.

Command:  python train.py --config distinanet --data /path/to/kitti/training
Expected: the paper reports MAE 0.645 m, RMSE 1.200, MRE 0.030, RMSLE 0.053, mAP 0.811 with
ImageNet-initialised, frozen-BN ResNet-101 (0.037 s per image on an A100).
ImageNet weights: torchvision's resnet101-63fe2227.pth, fetched, verified and converted once
(`model.backbone_weights=imagenet`, docs/interop.md); without a network, place the file with
`python -m distinajax.convert fetch-weights --depth 101 --file resnet101-63fe2227.pth`.
Training from scratch needs `--set model.backbone_weights= --set model.norm=group` (a frozen
BN without weights is an identity: refused at start).
Not run at this scale on the 2-core development machine.
"""

from distinajax.config import (
    AnchorConfig,
    Config,
    DataConfig,
    EvalConfig,
    LossConfig,
    ModelConfig,
    OptimConfig,
    TrainConfig,
)


def get_config() -> Config:
    return Config(
        name="distinanet",
        model=ModelConfig(depth=101, norm="frozen", train_norm_affine=False,
                          distance_head="bottleneck", variant="distinanet",
                          backbone_weights="imagenet",
                          conv_impl="auto"),  # per-shape matmul forms on CPU (docs/performance.md)
        anchors=AnchorConfig(),
        loss=LossConfig(distance_loss="huber", huber_delta=0.5, distance_weight=1.0),
        data=DataConfig(dataset="kitti", root="", min_side=608, max_side=1024,
                        canvas=(320, 1024), max_boxes=32, max_ignore=16, hflip_prob=0.5,
                        workers=2),
        optim=OptimConfig(learning_rate=5e-5, clip_norm=0.1),
        train=TrainConfig(batch_size=1, epochs=200, patience=20,
                          log_every=50),
        eval=EvalConfig(batch_size=1),
    )
