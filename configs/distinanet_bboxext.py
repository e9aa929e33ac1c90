"""DistinaNet-BBoxExt (Table I): the distance is a fifth channel of the box head.

Everything else as configs/distinanet.py (ResNet-101, Huber 0.5, Adam 5e-5, batch 1,
200 epochs, patience 20).

Command:  python train.py --config distinanet_bboxext --data /path/to/kitti/training
Expected: the paper's BBoxExt row; not run at this scale on the 2-core development machine.
"""

from distinajax import config as config_lib


def get_config() -> config_lib.Config:
    base = config_lib.load_preset("distinanet")
    return config_lib.replace(base, name="distinanet_bboxext", model={"variant": "bboxext"})
