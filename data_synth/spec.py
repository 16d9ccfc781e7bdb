"""Scene specifications: everything a render needs, frozen and serialisable to JSON."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from posekit.camera import Camera

__all__ = ["CameraSpec", "Occluder", "SceneSpec", "TagSpec", "as_mat3", "as_vec3"]

Vec3 = tuple[float, float, float]
Mat3 = tuple[Vec3, Vec3, Vec3]


def as_vec3(values: Any) -> Vec3:
    """Three floats as a tuple (JSON lists and numpy rows alike)."""
    x, y, z = (float(v) for v in values)
    return (x, y, z)


def as_mat3(rows: Any) -> Mat3:
    """A 3x3 matrix as a tuple of row tuples."""
    a, b, c = (as_vec3(row) for row in rows)
    return (a, b, c)


@dataclass(frozen=True)
class CameraSpec:
    """Intrinsics and distortion in OpenCV's conventions (see ``posekit.Camera``)."""

    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, ...] = ()
    model: str = "pinhole"

    def to_camera(self, width: int, height: int) -> Camera:
        return Camera.from_intrinsics(
            self.fx,
            self.fy,
            self.cx,
            self.cy,
            dist=np.array(self.dist, dtype=np.float64),
            width=width,
            height=height,
            model="fisheye" if self.model == "fisheye" else "pinhole",
        )


@dataclass(frozen=True)
class TagSpec:
    """One tag: family, id, size (side of its detection square, metres) and its pose.

    ``R`` (row-major 3x3) and ``t`` form ``tag2cam``: tag frame (x right, y up, z out of the
    printed face) to camera frame (x right, y down, z forward).
    """

    family: str
    id: int
    size: float
    R: tuple[tuple[float, float, float], ...]
    t: tuple[float, float, float]

    @property
    def rotation(self) -> np.ndarray:
        return np.array(self.R, dtype=np.float64)

    @property
    def translation(self) -> np.ndarray:
        return np.array(self.t, dtype=np.float64)


@dataclass(frozen=True)
class Occluder:
    """A flat-coloured polygon drawn over the tags, in pixel coordinates."""

    polygon: tuple[tuple[float, float], ...]
    gray: float = 40.0


@dataclass(frozen=True)
class SceneSpec:
    """A scene: image size, camera, tags and the imaging effects applied to them."""

    width: int
    height: int
    camera: CameraSpec
    tags: tuple[TagSpec, ...]
    seed: int = 0
    background: str = "texture"  # "texture", "flat"
    background_gray: float = 128.0
    lighting_gradient: float = 0.0  # peak-to-peak change of gain across the image, 0..1
    gain: float = 1.0  # overall brightness factor (low light < 1)
    blur_sigma: float = 0.0
    noise_sigma: float = 0.0
    jpeg_quality: int | None = None
    supersample: int = 4
    black: float = 20.0
    white: float = 235.0
    occluders: tuple[Occluder, ...] = field(default_factory=tuple)
    #: Blur the scene before the pixels integrate it, as a lens does (``render_scene``); the
    #: default blurs the rendered pixels, which moves an edge along a pixel row by up to
    #: 0.03 px with its sub-pixel phase (``data_synth.render``, "Blur").
    blur_first: bool = False
    #: Unsharp masking, as a camera's image processor sharpens before it compresses: the
    #: image plus ``sharpen`` times its difference from itself blurred by ``sharpen_sigma``
    #: pixels, after the noise (which it sharpens too). A step overshoots on both sides, by
    #: about 0.085 ``sharpen`` of its height at sigma 1 (blur 0.4-0.6): the halos of real
    #: photos (``test_sharpening_puts_halos_on_both_sides_of_a_step``).
    sharpen: float = 0.0
    sharpen_sigma: float = 1.0

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SceneSpec:
        camera = CameraSpec(**{**data["camera"], "dist": tuple(data["camera"].get("dist", ()))})
        tags = tuple(
            TagSpec(
                family=t["family"],
                id=int(t["id"]),
                size=float(t["size"]),
                R=as_mat3(t["R"]),
                t=as_vec3(t["t"]),
            )
            for t in data["tags"]
        )
        occluders = tuple(
            Occluder(
                tuple((float(x), float(y)) for x, y in o["polygon"]), float(o.get("gray", 40.0))
            )
            for o in data.get("occluders", ())
        )
        rest = {k: v for k, v in data.items() if k not in ("camera", "tags", "occluders")}
        return cls(camera=camera, tags=tags, occluders=occluders, **rest)

    @classmethod
    def from_json(cls, text: str) -> SceneSpec:
        return cls.from_dict(json.loads(text))

    def camera_model(self) -> Camera:
        return self.camera.to_camera(self.width, self.height)
