"""Camera-aware distance (`model.camera_aware`): does the distance survive another camera?

Trains ResNet-18 DistinaNet on generated scenes with KITTI's P2 (600 frames, seed 16,
128x416 canvas), twice: the plain model and the camera-aware one (the distance head
predicts metres of a reference camera, decoded with each image's own focal length). Both
are then evaluated on three generated test sets of the same 150 worlds (seed 17) rendered
with the focal length x1 (in-domain), x0.6 and x1.5: same image size, principal point,
objects and distances, so only the camera changes.

Command:  bash examples/camera_shift.sh          (generates, trains, evaluates, prints)
    or by hand:
          python train.py --config configs/experiments/camera_aware.py --workdir runs/camera/plain
          python train.py --config configs/experiments/camera_aware.py \\
              --set model.camera_aware=true --workdir runs/camera/aware
          python -m distinajax.data.synthetic --out cache/camera_f0.6 --frames 150 --seed 17 \\
              --focal-scale 0.6                    (and 1.0, 1.5)
          python evaluate.py --workdir runs/camera/aware --split test \\
              --set data.dataset=kitti --data cache/camera_f0.6 \\
              --set data.split_dir=cache/camera_splits --out runs/camera/aware/eval_f0.6
Expected (measured 2026-12-19 on the 2-core CPU, docs/results.md): MRE on matched
detections in-domain / focal x0.6 / x1.5: plain 0.138 / 0.522 / 0.300 (geometry: about
|1/k - 1| = 0.667 / 0.333), camera-aware 0.138 / 0.123 / 0.198 (0.89x and 1.44x of
in-domain: the 1.2x aim holds at x0.6, not at x1.5, where the objects under 10 m look
nearer than the training set has them). With --set data.scale_jitter=0.6,1.0 (camera-aware
only): 0.192 / 0.207 / 0.251. Each training 33-45 min wall here, shared with other jobs.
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
    """The plain model; the camera-aware run adds `--set model.camera_aware=true`."""
    return Config(
        name="camera_aware_experiment",
        model=ModelConfig(depth=18, norm="group", zero_init_residual=True,
                          distance_head="base", fpn_channels=64, head_channels=64,
                          head_convs=2, distance_bias_init=25.0),
        anchors=AnchorConfig(size_factor=3.0),
        loss=LossConfig(distance_loss="huber", huber_delta=0.5, distance_weight=1.0),
        data=DataConfig(dataset="synthetic", cache_dir="cache/synthetic_camera",
                        synthetic_frames=600, min_side=128, max_side=416, canvas=(128, 416),
                        max_boxes=24, max_ignore=16, hflip_prob=0.5, workers=0),
        optim=OptimConfig(learning_rate=1e-3, schedule="cosine", warmup_steps=30,
                          clip_norm=0.1),
        train=TrainConfig(seed=16, batch_size=4, epochs=5, patience=3, log_every=10,
                          progress=False),
        eval=EvalConfig(batch_size=4),
    )
