"""Shared fixtures: rendered scenes with ground truth, and the optional real photos."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from data_synth.render import TagTruth, render_scene
from data_synth.spec import CameraSpec, SceneSpec, TagSpec, as_mat3, as_vec3

REALDATA = Path(__file__).resolve().parents[1].parent / "shared" / "realdata"


@pytest.fixture(scope="session")
def realdata() -> Path:
    if not REALDATA.is_dir():
        pytest.skip(
            f"real photos not present at {REALDATA} (../shared/realdata beside the checkout)"
        )
    return REALDATA


def tag_spec(
    family: str = "tag36h11",
    tag_id: int = 7,
    *,
    size: float = 0.16,
    distance: float = 1.2,
    tilt_deg: tuple[float, float] = (20.0, 15.0),
    spin_deg: float = 10.0,
    offset: tuple[float, float] = (0.0, 0.0),
) -> TagSpec:
    """A tag facing the camera, tilted about its x and y axes and spun about its normal."""
    # Facing the camera: tag z (out of the face) along -z_cam, tag y (printed up) along -y_cam.
    facing = np.diag([1.0, -1.0, -1.0])
    R = facing @ Rotation.from_euler("xyz", [*tilt_deg, spin_deg], degrees=True).as_matrix()
    t = (offset[0], offset[1], distance)
    return TagSpec(family, tag_id, size, as_mat3(R.tolist()), as_vec3(t))


def scene(
    *tags: TagSpec,
    noise: float = 3.0,
    blur: float = 0.8,
    dist: tuple[float, ...] = (),
    seed: int = 1,
) -> tuple[SceneSpec, np.ndarray, list[TagTruth]]:
    spec = SceneSpec(
        1280,
        720,
        CameraSpec(900.0, 900.0, 639.5, 359.5, dist=dist),
        tuple(tags) or (tag_spec(),),
        seed=seed,
        blur_sigma=blur,
        noise_sigma=noise,
        lighting_gradient=0.2,
    )
    image, truth = render_scene(spec)
    return spec, image, truth
