"""posekit: camera pose from fiducial markers, orientation the trigonometry-free way.

See ``docs/conventions.md`` for every frame, order and unit.
"""

from posekit.camera import Camera
from posekit.detect import Detector, detect
from posekit.detection import Detection
from posekit.errors import (
    CameraFileError,
    ImageError,
    InvalidInputError,
    LayoutError,
    PosekitError,
)
from posekit.families import FAMILIES, Family, get_family
from posekit.layout import Body, Layout, LayoutTag
from posekit.locate import CameraLocation, body_orientation, locate_camera, resolve_with_layout
from posekit.mapping import MapSolution, map_layout, solve_map
from posekit.orientation import Orientation, angle_between, mixed_product
from posekit.pose import PoseSolution, TagPose, estimate_pose
from posekit.track import Tracker
from posekit.transform import Transform

__version__ = "0.1.0"

__all__ = [
    "FAMILIES",
    "Body",
    "Camera",
    "CameraFileError",
    "CameraLocation",
    "Detection",
    "Detector",
    "Family",
    "ImageError",
    "InvalidInputError",
    "Layout",
    "LayoutError",
    "LayoutTag",
    "MapSolution",
    "Orientation",
    "PoseSolution",
    "PosekitError",
    "TagPose",
    "Tracker",
    "Transform",
    "__version__",
    "angle_between",
    "body_orientation",
    "detect",
    "estimate_pose",
    "get_family",
    "locate_camera",
    "map_layout",
    "mixed_product",
    "resolve_with_layout",
    "solve_map",
]
