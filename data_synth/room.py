"""Rooms: tags of mixed sizes on walls, floor and furniture, and a camera walking through.

A room is a true tag layout (``posekit.Layout``, world frame: x and y along the floor, z up,
metres) and a walk: one ``cam2world`` per view. Each view renders as a :class:`SceneSpec` of
the tags it sees (in front of the camera, facing it, fully in the image, not overlapping a
nearer tag), with the ``standard`` preset's imaging effects. ``posekit synth --room`` writes
the views, ``truth_layout.yaml`` (the layout) and ``walk.jsonl`` (the camera per view); that
is what ``posekit map`` maps and ``posekit eval --layout`` compares against.

The default room is 6 x 5 x 2.7 m:

- 18 wall tags of 0.16 m (tag36h11 ids 0-17), five on each long wall and four on each short
  one, at 0.9-1.5 m height;
- 4 floor tags of 0.20 m (tag36h11 ids 20-23), 0.8-1 m from the walls;
- 10 furniture tags of 0.10 m on the tops and sides of three boxes (tag36h11 ids 30-35 and
  tag25h9 ids 0-3).

The walk circles the room's middle twice at 1.3-1.6 m height, looking out at the walls (and
along them) and down at the floor, so that each wall tag is seen from 1-4 m.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from data_synth.spec import CameraSpec, SceneSpec, TagSpec, as_mat3, as_vec3
from posekit.errors import InvalidInputError
from posekit.layout import Layout, LayoutTag
from posekit.pose import tag_object_points
from posekit.transform import Transform

__all__ = ["Room", "make_room", "room_specs"]

FloatArray = npt.NDArray[np.float64]

_CAMERA = CameraSpec(900.0, 900.0, 639.5, 359.5)
_SIZE = (1280, 720)
_ROOM = (6.0, 5.0, 2.7)

#: A tag is drawn in a view only when the camera sees its face at least this squarely (angle
#: between the face normal and the line of sight) and from this range of distances.
MAX_VIEW_ANGLE_DEG = 70.0
DISTANCE_M = (0.5, 4.5)
#: ... and its image is at least this many pixels a side, and this far inside the image.
MIN_SIDE_PX = 14.0
MARGIN_PX = 4.0


@dataclass(frozen=True)
class Room:
    """A room's true layout and a walk through it."""

    layout: Layout
    cam2world: tuple[Transform, ...]
    camera: CameraSpec
    width: int
    height: int


def _facing(normal: FloatArray, up: FloatArray) -> FloatArray:
    """A tag frame whose z is ``normal`` (out of the face) and whose y is ``up`` made square."""
    z = normal / np.linalg.norm(normal)
    y = up - z * (up @ z)
    y /= np.linalg.norm(y)
    return np.column_stack([np.cross(y, z), y, z])


def make_room(seed: int = 0) -> Layout:
    """The default room's true layout (module docstring), with a little jitter per seed.

    Parameters
    ----------
    seed : int
        Moves each tag by up to a few centimetres and turns it by up to a few degrees.

    Returns
    -------
    Layout
        World frame z up; wall tags face into the room.
    """
    rng = np.random.default_rng(seed)
    lx, ly, _ = _ROOM
    z_up = np.array([0.0, 0.0, 1.0])
    tags: dict[tuple[str, int], LayoutTag] = {}

    def add(family: str, marker: int, size: float, R: FloatArray, center: FloatArray) -> None:
        turn = Rotation.from_rotvec(rng.normal(0.0, np.radians(2.0), 3)).as_matrix()
        tags[(family, marker)] = LayoutTag(
            family, marker, size, Transform(R @ turn, center + rng.normal(0.0, 0.02, 3))
        )

    walls = [  # (point on the wall, inward normal, direction along it, length)
        (np.array([0.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0]), lx),
        (np.array([lx, 0.0, 0.0]), np.array([-1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]), ly),
        (np.array([lx, ly, 0.0]), np.array([0.0, -1.0, 0.0]), np.array([-1.0, 0.0, 0.0]), lx),
        (np.array([0.0, ly, 0.0]), np.array([1.0, 0.0, 0.0]), np.array([0.0, -1.0, 0.0]), ly),
    ]
    marker = 0
    for start, normal, along, length in walls:
        count = 5 if length > 5.5 else 4
        for k in range(count):
            height = 0.9 + 0.6 * ((k + marker) % 3) / 2.0
            center = start + along * length * (k + 0.5) / count + z_up * height
            add("tag36h11", marker, 0.16, _facing(normal, z_up), center)
            marker += 1
    for k, (x, y) in enumerate([(1.6, 2.5), (4.4, 2.5), (3.0, 1.3), (3.0, 3.7)]):
        yaw = rng.uniform(0.0, 2.0 * np.pi)
        up = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        add("tag36h11", 20 + k, 0.20, _facing(z_up, up), np.array([x, y, 0.0]))
    boxes = [(1.1, 1.0, 0.75), (4.9, 1.1, 0.5), (3.0, 4.1, 0.9)]  # box centres (x, y), heights
    furniture = [("tag36h11", 30 + i) for i in range(6)] + [("tag25h9", i) for i in range(4)]
    slot = 0
    for bx, by, top in boxes:
        toward = np.array([lx / 2 - bx, ly / 2 - by, 0.0])
        toward /= np.linalg.norm(toward)
        faces = [
            (_facing(z_up, toward), np.array([bx, by, top])),  # on the top
            (_facing(toward, z_up), np.array([bx, by, top * 0.6]) + 0.3 * toward),  # a side
        ]
        if slot + 4 <= len(furniture):
            side = np.cross(z_up, toward)
            faces += [
                (_facing(side, z_up), np.array([bx, by, top * 0.6]) + 0.3 * side),
                (_facing(z_up, toward), np.array([bx, by, top]) + 0.2 * side),
            ]
        for R, center in faces:
            if slot < len(furniture):
                family, number = furniture[slot]
                add(family, number, 0.10, R, center)
                slot += 1
    return Layout(tags, source="room")


def _walk(views: int, seed: int) -> list[Transform]:
    """Camera poses circling the room's middle, looking out and down (``cam2world``)."""
    rng = np.random.default_rng(seed + 7)
    lx, ly, _ = _ROOM
    poses = []
    for i in range(views):
        u = 2.0 * np.pi * 2.0 * i / views  # two laps
        position = np.array(
            [lx / 2 + 1.2 * np.cos(u), ly / 2 + 0.9 * np.sin(u), 1.45 + 0.15 * np.sin(3 * u)]
        )
        yaw = 2.5 * u + np.radians(rng.normal(0.0, 6.0))
        pitch = np.radians(-10.0 - 20.0 * (0.5 + 0.5 * np.sin(3.3 * u)) + rng.normal(0.0, 3.0))
        roll = np.radians(rng.normal(0.0, 4.0))
        forward = np.array(
            [np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)]
        )
        right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
        down = np.cross(forward, right)
        R = np.column_stack([right, down, forward])  # OpenCV camera axes in the world
        R = R @ Rotation.from_rotvec([0.0, 0.0, roll]).as_matrix()
        poses.append(Transform(R, position))
    return poses


def _visible(layout: Layout, world2cam: Transform, camera: CameraSpec) -> list[TagSpec]:
    model = camera.to_camera(*_SIZE)
    seen: list[tuple[float, TagSpec, FloatArray]] = []
    for tag in layout:
        tag2cam = world2cam * tag.tag2world
        corners = tag2cam.apply(tag_object_points(tag.size))
        distance = float(np.linalg.norm(tag2cam.t))
        if corners[:, 2].min() < 0.2 or not DISTANCE_M[0] <= distance <= DISTANCE_M[1]:
            continue
        facing = float(-(tag2cam.R[:, 2] @ tag2cam.t) / distance)
        if facing < np.cos(np.radians(MAX_VIEW_ANGLE_DEG)):
            continue
        pixels = model.project(corners)
        inside = (pixels >= MARGIN_PX).all() and (pixels <= np.array(_SIZE) - 1 - MARGIN_PX).all()
        sides = np.linalg.norm(pixels - np.roll(pixels, 1, axis=0), axis=1)
        if not inside or sides.min() < MIN_SIDE_PX:
            continue
        spec = TagSpec(
            tag.family, tag.id, tag.size, as_mat3(tag2cam.R.tolist()), as_vec3(tag2cam.t)
        )
        seen.append((distance, spec, pixels))
    seen.sort(key=lambda item: item[0])
    kept: list[tuple[TagSpec, FloatArray]] = []
    for _distance, spec, pixels in seen:  # nearest first: drop a tag that a nearer one covers
        if all(not _overlap(pixels, other) for _s, other in kept):
            kept.append((spec, pixels))
    return [spec for spec, _pixels in kept]


def _overlap(a: FloatArray, b: FloatArray, margin: float = 6.0) -> bool:
    """Whether two quads' bounding boxes, grown by ``margin`` pixels, intersect."""
    low_a, high_a = a.min(0) - margin, a.max(0) + margin
    low_b, high_b = b.min(0), b.max(0)
    return bool((low_a <= high_b).all() and (low_b <= high_a).all())


def room_specs(
    views: int,
    seed: int = 0,
    *,
    walk_seed: int | None = None,
    noise_seed: int | None = None,
    camera: CameraSpec | None = None,
) -> tuple[Room, list[SceneSpec]]:
    """The default room, a walk of ``views`` views through it, and each view's scene.

    Parameters
    ----------
    views : int
        At least 2.
    seed : int
        The room's jitter (and, by default, the walk and the noise).
    walk_seed : int, optional
        Another walk through the same room (default: ``seed``).
    noise_seed : int, optional
        Seeds the images' noise and background apart from the geometry (default: the walk's
        seed): several noise renders of one walk.
    camera : CameraSpec, optional
        The lens (default: 1280x720 pinhole, fx 900); its distortion model is rendered.

    Returns
    -------
    (Room, list of SceneSpec)
        The room and one scene per view, in walk order; imaging as the ``standard`` preset.
    """
    if not isinstance(views, int) or views < 2:
        raise InvalidInputError(f"Expected views to be an integer >= 2, got {views!r}.")
    layout = make_room(seed)
    walk_seed = seed if walk_seed is None else walk_seed
    walk = _walk(views, walk_seed)
    noise = walk_seed if noise_seed is None else noise_seed
    lens = _CAMERA if camera is None else camera
    rng = np.random.default_rng(noise + 101)
    specs = []
    for view, cam2world in enumerate(walk):
        tags = _visible(layout, cam2world.inv(), lens)
        specs.append(
            SceneSpec(
                *_SIZE,
                lens,
                tuple(tags),
                seed=noise * 1_000_003 + view,
                blur_sigma=0.8,
                noise_sigma=3.0,
                lighting_gradient=float(rng.uniform(0.0, 0.3)),
            )
        )
    return Room(layout, tuple(walk), lens, *_SIZE), specs
