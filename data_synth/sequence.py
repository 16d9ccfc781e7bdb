"""Frame sequences: one tag moving smoothly through a scene, with per-frame ground truth.

Each kind is a trajectory of one tag (``tag2cam`` per frame) in front of one camera; every frame
is rendered with its own noise (seeded by the frame), so that a per-frame pose choice and a
tracked one can be compared against the truth (``posekit synth --sequence KIND``).

- ``drift``: a far (4.75-5.5 m) near-frontal 0.16 m tag drifting slowly sideways while its
  tilt wanders (2-10 degrees to the line of sight): the single-view flip case; the default
  pipeline picks the wrong solution in about 15 % of its frames.
- ``turn``: a tag at 2.5 m turning about its vertical axis from -35 to +35 degrees, through
  frontal.
- ``static``: the same pose in every frame (jitter).
- ``reenter``: a tag at 2 m that slides out of the view to one side and comes back.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.spatial.transform import Rotation

from data_synth.spec import CameraSpec, SceneSpec, TagSpec, as_mat3, as_vec3
from posekit.errors import InvalidInputError

__all__ = ["SEQUENCES", "sequence_specs"]

#: Facing the camera: tag z (out of the face) along -z_cam, tag y (printed up) along -y_cam.
_FACING = np.diag([1.0, -1.0, -1.0])
_CAMERA = CameraSpec(900.0, 900.0, 639.5, 359.5)
_SIZE = (1280, 720)

#: A pose at phase u in [0, 1] of a sequence: (rotation about the tag's own x, y, z in
#: degrees, position in the camera frame in metres).
Trajectory = Callable[[float], tuple[tuple[float, float, float], tuple[float, float, float]]]


def _drift(u: float) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    tilt = 5.0 + 3.0 * np.sin(2 * np.pi * u * 1.5)
    return (tilt * np.cos(2 * np.pi * u), tilt * np.sin(2 * np.pi * u), 10.0), (
        -0.6 + 1.2 * u,
        0.1 * np.sin(2 * np.pi * u),
        4.75 + 0.75 * np.sin(np.pi * u),
    )


def _turn(u: float) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    return (1.0, -35.0 + 70.0 * u, 0.0), (0.05, 0.0, 2.5)


def _static(u: float) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    return (15.0, 20.0, 5.0), (0.1, -0.05, 2.0)


def _reenter(u: float) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    # Out past the right edge (x = 1.6 m at 2 m is beyond the 1280 px view) and back.
    return (10.0, -15.0, 0.0), (1.9 * np.sin(np.pi * u), 0.0, 2.0)


SEQUENCES: dict[str, Trajectory] = {
    "drift": _drift,
    "turn": _turn,
    "static": _static,
    "reenter": _reenter,
}


def sequence_specs(kind: str, frames: int, seed: int = 0) -> list[SceneSpec]:
    """The frames of a sequence, each a :class:`SceneSpec` (one camera, one tag, id 7).

    Parameters
    ----------
    kind : {"drift", "turn", "static", "reenter"}
    frames : int
        At least 2.
    seed : int
        Seeds each frame's noise and the background texture.

    Returns
    -------
    list of SceneSpec
        In frame order. A frame where the tag is out of view has no tag.
    """
    if kind not in SEQUENCES:
        raise InvalidInputError(
            f"Expected sequence to be one of {', '.join(SEQUENCES)}, got {kind!r}."
        )
    if not isinstance(frames, int) or frames < 2:
        raise InvalidInputError(f"Expected frames to be an integer >= 2, got {frames!r}.")
    camera = _CAMERA.to_camera(*_SIZE)
    specs = []
    for frame in range(frames):
        angles, position = SEQUENCES[kind](frame / (frames - 1))
        R = _FACING @ Rotation.from_euler("xyz", angles, degrees=True).as_matrix()
        tag = TagSpec("tag36h11", 7, 0.16, as_mat3(R.tolist()), as_vec3(position))
        corners = np.array([[sx, sy, 0.0] for sx in (-1, 1) for sy in (-1, 1)]) * 0.1
        pixels = camera.project(corners @ R.T + np.array(position))
        inside = (pixels >= 2).all() and (pixels < np.array(_SIZE) - 3).all()
        specs.append(
            SceneSpec(
                *_SIZE,
                _CAMERA,
                (tag,) if inside else (),
                seed=seed * 1_000_003 + frame,
                blur_sigma=0.8,
                noise_sigma=3.0,
                lighting_gradient=0.1,
            )
        )
    return specs
