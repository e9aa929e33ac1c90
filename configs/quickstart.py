"""The embedded default: ResNet-18 DistinaNet on generated KITTI-format scenes, on a CPU.

Generates 600 synthetic frames into cache/synthetic (once), trains at a 160x512 canvas
with narrow heads, validates every epoch with early stopping, then evaluates the best
checkpoint on the test split with the paper's protocol, next to a pinhole baseline
(f * H_class / h_box on the same detections).

Command:  python train.py            (the same as: python train.py --config quickstart)
Expected: about 20-27 minutes on a 2-core CPU (train, validate and the test evaluation);
see README.md for the numbers it reached.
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
        name="quickstart",
        model=ModelConfig(depth=18, norm="group", zero_init_residual=True,
                          distance_head="base", fpn_channels=128, head_channels=128,
                          head_convs=2, distance_bias_init=25.0),
        # `python -m distinajax.data anchors` finds 1.75 best for coverage (75 % of objects
        # against 59 % at 3.0), but measured end to end 1.75 gave the same mAP and a worse
        # distance MAE (2.52 m vs 1.80 m, README): 3.0 stays.
        anchors=AnchorConfig(size_factor=3.0),
        loss=LossConfig(distance_loss="huber", huber_delta=0.5, distance_weight=1.0),
        data=DataConfig(dataset="synthetic", cache_dir="cache/synthetic", synthetic_frames=600,
                        min_side=160, max_side=512, canvas=(160, 512), max_boxes=24,
                        max_ignore=16, hflip_prob=0.5, workers=0),
        optim=OptimConfig(learning_rate=1e-3, schedule="cosine", warmup_steps=50,
                          clip_norm=0.1),
        train=TrainConfig(seed=16, batch_size=4, epochs=5, patience=4, log_every=10),
        eval=EvalConfig(batch_size=4),
    )
