"""posekit: camera pose from fiducial markers, orientation the trigonometry-free way."""

from posekit.errors import CameraFileError, ImageError, InvalidInputError, PosekitError
from posekit.orientation import Orientation, angle_between, mixed_product

__version__ = "0.1.0"

__all__ = [
    "CameraFileError",
    "ImageError",
    "InvalidInputError",
    "Orientation",
    "PosekitError",
    "__version__",
    "angle_between",
    "mixed_product",
]
