"""Synthetic KITTI-format road scenes: the project's embedded default dataset.

Every frame is a pinhole rendering with KITTI's P2 (1242x375; or another `Camera`: focal
length, principal point, image size, with the same worlds per seed) of a flat-ground world seen
from a camera 1.65 m above the road (KITTI camera coordinates: x right, y down, z forward,
ground at y = +1.65). A frame holds a road with lanes, markings, kerbs and sidewalks, sky,
a distant skyline, buildings or trees beside the road, and about five objects of KITTI's
classes and sizes (cars as body + cabin with wheels, vans, trucks, trams, pedestrians,
cyclists ...), shaded per face, standing on the ground with KITTI-like distances.

Labels follow from the rendering, never the other way round: objects are drawn far to
near into the image and into an object-id buffer; each object's 2D box is the extent of
its visible pixels, `occluded` comes from the visible share of its own silhouette,
`truncated` from the share of its projected 3D box outside the frame. Objects that end up
too small or mostly hidden stay in the image and are written as `DontCare` regions.

Frame i depends only on `np.random.default_rng([seed, i])`, so frames are independent,
parallel and byte-identical on rerun.

    python -m distinajax.data.synthetic --out DIR --frames N --seed 16 [--layouts CSV]
        [--focal F | --focal-scale K] [--principal-point CX,CY] [--image-size HxW]

writes DIR/image_2/XXXXXX.png, DIR/label_2/XXXXXX.txt, DIR/calib/XXXXXX.txt,
DIR/{train,val,test}.txt and DIR/synthetic.json, the manifest (see `cache`).

Modules, each using only those above it:
    camera      image size, KITTI's calibration (P2), Camera, 3D boxes, projection, angles
    scene       Scene and SceneObject (what a frame shows), ground footprints
    layout      sampling scenes and KITTI-like layouts; layouts from a KITTI label CSV
    parts       the 3D parts of each class (car body + cabin, limbs, wheels ...)
    draw        2D draw operations in fixed point, replay, shading, convex parts to ops
    background  sky, ground and road markings, buildings, trees, lamps, walls, shadows
    labels      boxes from the id buffer, truncation, occlusion levels, DontCare, lines
    render      one frame: painter's order, id buffer, camera look; render_frame
    cache       frame files, manifest, folder ownership checks, generate, is_complete
    cli         the command line (`python -m distinajax.data.synthetic`)

Python API:
    generate(out_dir, frames, seed=16, layouts_csv=None, workers=0, camera=KITTI_CAMERA,
             mix="kitti") -> stats dict    # mix: MIXES, "quickstart" for the quickstart
    is_complete(out_dir, frames, seed=16, layouts_csv=None, camera=KITTI_CAMERA, mix="kitti")
        -> bool
    check_output_folder(out_dir) -> files it wrote earlier; ForeignFolderError otherwise
    render_frame(seed, index, layout=None, camera=KITTI_CAMERA)
        -> (image [H, W, 3] BGR ([375, 1242, 3] for KITTI's camera), labels, objects)
    Camera(focal, cx, cy, height, width); KITTI_CAMERA.scaled(0.6): focal x0.6
    sample_layout(seed, index, mix=KITTI_MIX) -> (scene, objects)  # no rendering
    load_kitti_layouts(csv_path) -> [(filename, objects)]
    box_corners(h, w, l, x, y, z, ry) / project(points) / observation_angle(ry, x, z)
"""

from distinajax.data.synthetic.cache import (
    GENERATOR,
    GENERATOR_VERSION,
    MANIFEST,
    PNG_PARAMS,
    ForeignFolderError,
    check_output_folder,
    frame_files,
    frame_id,
    generate,
    is_complete,
    owned_files,
    read_manifest,
    summarize,
)
from distinajax.data.synthetic.camera import (
    CALIB,
    CAMERA_CENTRE,
    CAMERA_HEIGHT,
    FOCAL,
    IMAGE_H,
    IMAGE_W,
    P2,
    Z_NEAR,
    Camera,
    box_corners,
    calib_text,
    observation_angle,
    project,
    rotation_y,
    wrap_angle,
)
from distinajax.data.synthetic.camera import KITTI as KITTI_CAMERA
from distinajax.data.synthetic.cli import camera_from_args, main
from distinajax.data.synthetic.labels import (
    FULLY_VISIBLE,
    MIN_BOX_HEIGHT,
    MIN_DEPTH,
    MIN_VISIBLE,
    Label,
    label_objects,
)
from distinajax.data.synthetic.layout import (
    CLASS_COUNTS,
    CLASS_DIMS,
    COUNT_HIST,
    EGO_BOX,
    KITTI_MIX,
    MIXES,
    QUICKSTART_MIX,
    Z_QUANTILES,
    ObjectMix,
    dress,
    fit_road,
    load_kitti_layouts,
    object_mix,
    sample_layout,
    sample_objects,
    sample_scene,
)
from distinajax.data.synthetic.render import render_frame, render_scene
from distinajax.data.synthetic.scene import Scene, SceneObject

__all__ = [
    "CALIB",
    "CAMERA_CENTRE",
    "CAMERA_HEIGHT",
    "CLASS_COUNTS",
    "CLASS_DIMS",
    "COUNT_HIST",
    "EGO_BOX",
    "FOCAL",
    "FULLY_VISIBLE",
    "GENERATOR",
    "GENERATOR_VERSION",
    "IMAGE_H",
    "IMAGE_W",
    "KITTI_CAMERA",
    "KITTI_MIX",
    "MANIFEST",
    "MIN_BOX_HEIGHT",
    "MIN_DEPTH",
    "MIN_VISIBLE",
    "MIXES",
    "P2",
    "PNG_PARAMS",
    "QUICKSTART_MIX",
    "Z_NEAR",
    "Z_QUANTILES",
    "ForeignFolderError",
    "Label",
    "ObjectMix",
    "Scene",
    "SceneObject",
    "Camera",
    "box_corners",
    "calib_text",
    "camera_from_args",
    "check_output_folder",
    "dress",
    "fit_road",
    "frame_files",
    "frame_id",
    "generate",
    "is_complete",
    "label_objects",
    "load_kitti_layouts",
    "main",
    "object_mix",
    "observation_angle",
    "owned_files",
    "project",
    "read_manifest",
    "render_frame",
    "render_scene",
    "rotation_y",
    "sample_layout",
    "sample_objects",
    "sample_scene",
    "summarize",
    "wrap_angle",
]
