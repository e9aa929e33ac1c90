"""Fit the 30 real KITTI frames of ../shared/data/kitti_sample at the paper's 320x1024 canvas.

A consistency check of the whole chain on real KITTI geometry (reader, resize, anchors,
matcher, losses, decode, NMS, metrics): a from-scratch ResNet-18 (group norm, no ImageNet
weights) trained on the 30 frames and evaluated on the same 30 frames must reach a high
mAP and a small distance error. It says nothing about generalisation.

Command (the three split files list all 30 frames, so train = val = test):
    mkdir -p runs/fit30_splits && for s in train val test; do \\
      ls ../shared/data/kitti_sample/label_2 | sed 's/\\.txt$//' > runs/fit30_splits/$s.txt; done
    python train.py --config kitti_sample_fit --data ../shared/data/kitti_sample \\
      --set data.split_dir=runs/fit30_splits --workdir runs/fit30
Expected: 1050 steps in at most 66 minutes on a 2-core CPU (measured beside another job);
on the 30 frames mAP about 0.98 and a distance MAE about 1.2 m, 0.6 m without the one Tram
at 91 m that is not learned (docs/results.md, "Learning shown on real KITTI": the numbers,
per class and distance).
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
        name="kitti_sample_fit",
        model=ModelConfig(depth=18, norm="group", zero_init_residual=True,
                          distance_head="base", fpn_channels=64, head_channels=64,
                          head_convs=2, distance_bias_init=20.0, conv_impl="auto",
                          # the quickstart's distance output (configs/quickstart.py; each
                          # measured on these frames in docs/results.md)
                          distance_output_scale=10.0, distance_level_factor=2.0,
                          distance_position="row"),
        # `python -m distinajax.data anchors ../shared/data/kitti_sample --config
        # kitti_sample_fit`: size_factor 2.0 gives 97.9 % of the objects an anchor at IoU
        # 0.5 on this canvas, against 82.1 % at the reference's 4.0.
        anchors=AnchorConfig(size_factor=2.0),
        loss=LossConfig(distance_loss="huber", huber_delta=0.5, distance_weight=1.0),
        data=DataConfig(dataset="kitti", root="", min_side=608, max_side=1024,
                        canvas=(320, 1024), max_boxes=32, max_ignore=16, hflip_prob=0.0,
                        workers=0, allow_split_overlap=True),  # train = val = test
        optim=OptimConfig(learning_rate=1e-3, schedule="cosine", warmup_steps=30,
                          clip_norm=0.1),
        train=TrainConfig(seed=16, batch_size=2, epochs=70, eval_every_epochs=10,
                          patience=0, log_every=15),
        eval=EvalConfig(batch_size=2),
    )
