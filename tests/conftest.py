"""Shared fixtures: rendered scenes with ground truth, and the optional real photos."""

from __future__ import annotations

import io
import os
import signal
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import posekit
from data_synth.render import TagTruth, render_scene
from data_synth.spec import CameraSpec, SceneSpec, TagSpec, as_mat3, as_vec3
from posekit import Layout, Transform
from posekit.engines.local import keep_freed_memory
from posekit.records import read_jsonl

REALDATA = Path(__file__).resolve().parents[1].parent / "shared" / "realdata"


def pytest_configure(config: pytest.Config) -> None:
    """Each test process keeps freed memory for reuse, as posekit's batch workers do: the
    suite renders and detects hundreds of scenes, and with glibc's defaults their arrays came
    from fresh pages (the in-process engine set this anyway, at a point that depended on the
    order in which the tests ran)."""
    keep_freed_memory()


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


CAMERA = CameraSpec(900.0, 900.0, 639.5, 359.5)
#: The camera 2.2 m from a wall (the world's z = 0 plane, z out of it), looking into it.
CAM2WORLD = Transform(
    np.diag([1.0, -1.0, -1.0]) @ Rotation.from_euler("xyz", [12, -9, 4], degrees=True).as_matrix(),
    [0.25, 0.1, 2.2],
)


def board(ids: range = range(6), spacing: float = 0.3, size: float = 0.16) -> Layout:
    """Tags in a 3 x 2 grid on the wall, upright (tag frame = world frame)."""
    tags = []
    for n, i in enumerate(ids):
        x, y = (n % 3 - 1) * spacing, (n // 3 - 0.5) * spacing
        tags.append(
            {"id": i, "center": [x, y, 0.0], "nose": [x + 0.1, y, 0.0], "side": [x, y + 0.1, 0.0]}
        )
    return Layout.from_dict({"family": "tag36h11", "size": size, "tags": tags})


def render_layout(
    layout: Layout,
    cam2world: Transform = CAM2WORLD,
    seed: int = 1,
    moved: dict[int, np.ndarray] | None = None,
) -> tuple[np.ndarray, posekit.Camera]:
    world2cam = cam2world.inv()
    specs = []
    for tag in layout:
        tag2world = tag.tag2world
        if moved and tag.id in moved:
            tag2world = Transform(tag2world.R, tag2world.t + moved[tag.id])
        tag2cam = world2cam * tag2world
        specs.append(TagSpec(tag.family, tag.id, tag.size, as_mat3(tag2cam.R), as_vec3(tag2cam.t)))
    spec = SceneSpec(1280, 720, CAMERA, tuple(specs), seed=seed, blur_sigma=0.8, noise_sigma=3.0)
    image, _ = render_scene(spec)
    return image, spec.camera_model()


#: Three tags on one rigid body, 0.5 m apart (body frame, metres).
ON_BODY = {0: [0.0, 0.0, 0.0], 1: [0.5, 0.0, 0.0], 2: [0.0, 0.5, 0.0]}


def body_scene(
    R_euler: tuple[float, float, float], seed: int
) -> tuple[Transform, list[posekit.Detection], posekit.Camera]:
    body2cam = Transform(
        np.diag([1.0, -1.0, -1.0]) @ Rotation.from_euler("xyz", R_euler, degrees=True).as_matrix(),
        [0.1, 0.05, 3.0],
    )
    specs = []
    for i, point in ON_BODY.items():
        tag2cam = body2cam * Transform(np.eye(3), np.array(point) - [0.25, 0.25, 0.0])
        specs.append(TagSpec("tag36h11", i, 0.16, as_mat3(tag2cam.R), as_vec3(tag2cam.t)))
    spec = SceneSpec(1280, 720, CAMERA, tuple(specs), seed=seed, blur_sigma=0.8, noise_sigma=3.0)
    image, _ = render_scene(spec)
    camera = spec.camera_model()
    return body2cam, posekit.detect(image, camera=camera, tag_size=0.16), camera


def imread(path: str | Path, flags: int = cv2.IMREAD_COLOR) -> np.ndarray:
    """``cv2.imread`` of a file the test wrote: an array, never None."""
    image = cv2.imread(str(path), flags)
    assert image is not None, path
    return image


def pose_of(det: posekit.Detection) -> posekit.TagPose:
    """A detection's pose, for detections made with a camera and a size."""
    assert det.pose is not None, (det.family, det.id)
    return det.pose


# Processes: killing batch workers for real (Linux /proc) -------------------------------------


def descendants(pid: int) -> list[int]:
    """Every process below ``pid`` (the fork server and its pool workers among them)."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        children.setdefault(int(fields[1]), []).append(int(entry.name))
    out, todo = [], [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            out.append(child)
            todo.append(child)
    return out


def holding(pid: int, target: Path) -> bool:
    """Whether process ``pid`` has ``target`` open."""
    try:
        return any(os.readlink(fd) == str(target) for fd in Path(f"/proc/{pid}/fd").iterdir())
    except OSError:
        return False


class Killer(threading.Thread):
    """SIGKILLs any process under ``root`` that opens ``target``, up to ``times`` times."""

    def __init__(self, root: int, target: Path, times: int) -> None:
        super().__init__(daemon=True)
        self.root, self.target, self.times = root, target.resolve(), times
        self.killed = 0
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set() and self.killed < self.times:
            for pid in descendants(self.root):
                if holding(pid, self.target):
                    os.kill(pid, signal.SIGKILL)
                    self.killed += 1
                    while holding(pid, self.target):
                        time.sleep(0.001)
                    break
            time.sleep(0.0005)


def per_image(out: Path) -> dict[str, list[tuple[int, tuple[float, ...]]]]:
    found: dict[str, list[tuple[int, tuple[float, ...]]]] = {}
    for record in read_jsonl(io.StringIO(out.read_text())):
        corners = tuple(np.ravel(record["corners"]).tolist())
        found.setdefault(Path(record["image"]).name, []).append((record["id"], corners))
    return found


def rendered_with_big_image(data: Path, scenes: int, big_after: int) -> Path:
    """``scenes`` rendered ``standard`` images in ``data/images`` and, named after image
    ``big_after``, a 3x enlarged noisy copy of the first that takes a while to decode (a
    worker reading it can be caught holding it open). Returns the big image's path."""
    from data_synth.dataset import write_dataset

    write_dataset(out=data, preset="standard", scenes=scenes, seed=3)
    images = sorted((data / "images").iterdir())
    big = cv2.resize(imread(images[0], cv2.IMREAD_GRAYSCALE), None, fx=3, fy=3)
    noise = np.random.default_rng(0).integers(0, 12, size=tuple(big.shape), dtype=np.uint8)
    path = data / "images" / f"{images[big_after].stem}_big.png"
    cv2.imwrite(str(path), cv2.add(big, noise))
    return path


def warped_marker(
    rng: np.random.Generator, dictionary: cv2.aruco.Dictionary, marker_id: int, side: float
) -> np.ndarray:
    """One marker as a camera sees it: ``side`` px, turned, tilted up to 60 deg, its corners
    jittered; blur 0.5-1.5 px, contrast 70-220 gray levels, noise 3."""
    cells = dictionary.markerSize + 2
    drawn = cv2.copyMakeBorder(
        dictionary.generateImageMarker(marker_id, cells * 20), 20, 20, 20, 20,
        cv2.BORDER_CONSTANT, value=255,
    )  # fmt: skip
    edge = drawn.shape[0] - 20
    square = np.array([[20, 20], [edge, 20], [edge, edge], [20, edge]], np.float32) - 0.5
    angle = rng.uniform(0.0, 2.0 * np.pi)
    turn = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    shape = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * side / 2
    shape[:, 1] *= np.cos(np.radians(rng.uniform(0.0, 60.0)))
    quad = shape @ turn.T + 100.0 + rng.normal(0.0, side * 0.03, (4, 2))
    to_image = cv2.getPerspectiveTransform(square, quad.astype(np.float32))
    image = cv2.warpPerspective(
        drawn, to_image, (200, 200), flags=cv2.INTER_LINEAR, borderValue=255
    )
    black, white = rng.uniform(20, 80), rng.uniform(150, 240)
    image = cv2.GaussianBlur(black + (white - black) * image / 255.0, (0, 0), rng.uniform(0.5, 1.5))
    return np.clip(image + rng.normal(0.0, 3.0, image.shape), 0, 255).astype(np.uint8)
