"""Dataset readers (KITTI layout, reference CSV format), split files and the read summary.

Light on purpose: numpy only; cv2 is imported when an image is actually decoded.
"""

from distinajax.data.csv_format import read_class_list, read_csv_dataset, write_csv_dataset
from distinajax.data.images import decode_image, read_image_size
from distinajax.data.kitti import (
    LabelParser,
    list_frame_ids,
    parse_label_text,
    read_calib_p2,
    read_kitti,
    resolve_classes,
)
from distinajax.data.records import DataFormatError, FrameAnnotation
from distinajax.data.splits import SPLIT_NAMES, make_split, read_split, write_split
from distinajax.data.summary import ReadSummary

__all__ = [
    "SPLIT_NAMES",
    "DataFormatError",
    "FrameAnnotation",
    "LabelParser",
    "ReadSummary",
    "decode_image",
    "list_frame_ids",
    "make_split",
    "parse_label_text",
    "read_calib_p2",
    "read_class_list",
    "read_csv_dataset",
    "read_image_size",
    "read_kitti",
    "read_split",
    "resolve_classes",
    "write_csv_dataset",
    "write_split",
]
