"""The embedded default: ResNet-18 DistinaNet on generated KITTI-format scenes, on a CPU.

Generates 600 scenes into cache/synthetic_quickstart (once; 420 train / 60 val / 120 test,
seed 16) with the quickstart's objects: KITTI's three benchmark classes, 60 % cars and 20 %
each pedestrians and cyclists, at 4-32 m, 3-8 a frame (KITTI: 8 classes, 70 % cars, 3-85 m,
0-22 a frame; `data.synthetic_mix=kitti` gives those). Trains from scratch at a 160x512 canvas with
64-channel FPN and heads, validates every epoch (the best validation mAP is kept), then
evaluates that checkpoint on the test split with the paper's protocol, beside the pinhole
prior f * H_class / h_box on the same detections, and prints a summary with the next steps.

Command:  python train.py            (the same as: python train.py --config quickstart)
Expected: about 11 minutes on a 2-core CPU, everything included; on its 120 test scenes
mAP about 0.50 (0.44-0.50 over seeds 16-18) and a distance MAE about 0.56x the pinhole
prior's (0.55-0.59x; README.md: the numbers, the machine and the spread).

Choices, each measured end to end (docs/results.md, "The quickstart"):
- the class shares (data.synthetic_mix quickstart): 60 % cars, nearer KITTI's 82 % of
  these three classes than the even shares before (ratio 0.56 against 0.65, mAP 0.497
  against 0.524 on seed 16); cars' distances beat the prior's by 56 %, pedestrians' and
  cyclists' about match it.
- anchors.allow_low_quality: every object gets its best anchor even below IoU 0.5 (as
  torchvision's RetinaNet); 27 % of these objects have no anchor at 0.5.
- anchors.size_factor 3.0, not the 2.0 that covers more objects: 2.0 gives fewer positive
  anchors per object (5.8 against 10.9) and trained worse (mAP 0.381 against 0.431, on
  the even shares).
- model.distance_output_scale 10: the distance conv's unit is 10 m, so Adam's steps move
  the output ten times as far (the paper's is 1).
- model.distance_level_factor 2: each pyramid level's distances are half the level's below
  (an object twice the size in pixels is half as far), so the heads, which share their
  weights across levels, learn only the rest (the paper's is 1).
- model.distance_position row: the distance head also sees where each row lies in the image
  (one camera over flat ground: an object's bottom row tells its distance); the paper's is
  none.
- 64-channel FPN and heads (a third fewer operations than 128) and one data worker process
  (loading overlaps the step): 5 epochs (525 steps) fit in 10-11 minutes; 4 gave mAP
  0.490 and 0.67x (even shares), and the runs measured keep their last step, so it is not
  yet converged.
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
                          distance_head="base", fpn_channels=64, head_channels=64,
                          head_convs=2, distance_bias_init=18.0, distance_output_scale=10.0,
                          distance_level_factor=2.0, distance_position="row"),
        anchors=AnchorConfig(size_factor=3.0, allow_low_quality=True),
        loss=LossConfig(distance_loss="huber", huber_delta=0.5, distance_weight=1.0),
        data=DataConfig(dataset="synthetic", cache_dir="cache/synthetic_quickstart",
                        synthetic_frames=600, synthetic_mix="quickstart", min_side=160,
                        max_side=512, canvas=(160, 512), max_boxes=24, max_ignore=16,
                        hflip_prob=0.5, workers=1),
        optim=OptimConfig(learning_rate=1e-3, schedule="cosine", warmup_steps=50,
                          clip_norm=0.1),
        train=TrainConfig(seed=16, batch_size=4, epochs=5, patience=4, log_every=10),
        eval=EvalConfig(batch_size=4),
    )
