"""Tiny config for tests: a 96x320 canvas, a narrow ResNet-18 DistinaNet, a few steps.

The backbone is a quarter of ResNet-18's width (model.backbone_width 16): the same layers
and programs to compile, a sixteenth of the parameters to step and checkpoint.

Command:  python train.py --config tiny --workdir /tmp/tiny
Expected: runs in well under a minute on a 2-core CPU; the numbers mean nothing (24
generated frames), it only proves the whole loop: train, validate, checkpoint, resume.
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
        name="tiny",
        model=ModelConfig(depth=18, norm="group", group_norm_groups=8, backbone_width=16,
                          distance_head="base", fpn_channels=32, head_channels=32,
                          head_convs=2, distance_bias_init=20.0),
        anchors=AnchorConfig(),
        loss=LossConfig(distance_loss="huber", distance_weight=0.1),
        data=DataConfig(dataset="synthetic", cache_dir="cache/synthetic_tiny",
                        synthetic_frames=24, min_side=96, max_side=320, canvas=(96, 320),
                        max_boxes=24, max_ignore=8),
        optim=OptimConfig(learning_rate=1e-3, clip_norm=0.1),
        train=TrainConfig(seed=16, batch_size=2, epochs=2, log_every=2, patience=5,
                          progress=False),
        eval=EvalConfig(batch_size=2),
    )
