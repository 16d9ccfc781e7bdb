"""Camera pose from several tags (``posekit.locate_camera``) and body orientation from tag
positions (``posekit.body_orientation``), on rendered scenes, against single tags in the same run.

Run: ``.venv/bin/python bench/locate.py [--scenes 40] [--noise-renders 200] [--board-scenes 200]
[--blur-first] [--only-boards]``

1. Boards of 4-12 tags on a wall, random camera poses: median rotation and position error of
   the joint pose against the best single tag of the same image (the one nearest the truth,
   an upper bound on what any single-tag choice could do).
2. The same with one tag moved 20 cm in the scene (the layout not told): is it dropped, and
   does the pose keep case 1's margins?
3. Covariance honesty: one scene rendered with fresh noise many times; the share of renders
   whose rotation and position errors fall within the reported 2 sigma, per axis.
4. Three tags 0.5 m apart on a body at 3 m: median error of the orientation from their
   positions (as measured, and fitted to the body's declared shape) against each tag's own
   rotation.
5. Covariance over many scenes (issue 12, item 5): 3x3 boards of 0.10 m tags, the camera
   1-3.5 m from the board's centre, up to 60 deg off its normal, one render each; the share
   of scenes whose camera-position error lies within the reported 2-sigma region (3-D
   Mahalanobis distance squared <= 8.02, the 95.45 % point of a chi-square of 3 degrees of
   freedom; target 0.90-0.99), split by the tags' cell size in pixels, with the error along
   the line of sight over its reported sigma (a mean away from 0 is a bias the covariance
   does not hold) and the lateral Mahalanobis distance squared per degree of freedom. Twice:
   on renders that blur the integrated pixels, as the presets do, and on renders blurred
   before the pixels integrate, as a lens does (``SceneSpec.blur_first``). The first moves
   an edge along a pixel row or column by up to 0.03 px with its sub-pixel phase
   (``data_synth.render``, "Blur"): an error the residuals do not show, which the corner
   covariance holds per side (``posekit.refine.PHASE_ERROR_PX``; without it 0.843 and 0.945
   of 200 scenes, with it 0.934 and 0.955).
"""

from __future__ import annotations

import argparse

import numpy as np
from scipy.spatial.transform import Rotation

import posekit
from data_synth.render import render_scene
from data_synth.spec import CameraSpec, SceneSpec, TagSpec, as_mat3, as_vec3
from posekit import CameraLocation, Detection, Layout, Transform, body_orientation, locate_camera
from posekit.detect import REFINE_MODES
from posekit.orientation import angle_between

CAMERA = CameraSpec(900.0, 900.0, 639.5, 359.5)
SIZE = 0.16


def deg(R1: np.ndarray, R2: np.ndarray) -> float:
    return float(np.degrees(angle_between(R1, R2)))


def posed(det: Detection) -> posekit.TagPose:
    """The detection's pose: every detection here was given a camera and a size."""
    assert det.pose is not None, (det.family, det.id)
    return det.pose


def board_layout(n: int, rng: np.random.Generator) -> Layout:
    cols = int(np.ceil(np.sqrt(n * 1.5)))
    tags = []
    for i in range(n):
        x, y = (i % cols - (cols - 1) / 2) * 0.25, (i // cols - 1) * 0.25
        tags.append({"id": int(i), "center": [x, y, 0.0], "quat_xyzw": [0, 0, 0, 1]})
    return Layout.from_dict({"size": SIZE, "tags": tags})


def random_camera(rng: np.random.Generator) -> Transform:
    """A camera 2-3.5 m from the wall, looking at the board's centre within 20 degrees."""
    facing = np.diag([1.0, -1.0, -1.0])
    R = facing @ Rotation.from_euler("xyz", rng.uniform(-20, 20, 3), degrees=True).as_matrix()
    return Transform(R, -R[:, 2] * rng.uniform(2.0, 3.5))


#: Whether the renders blur before the pixels integrate (``--blur-first``).
BLUR_FIRST = [False]
#: The corner refinement of case 5 (``--refine``).
REFINE = ["edges"]


def render(
    layout: Layout, cam2world: Transform, seed: int, moved: dict[int, np.ndarray] | None = None
) -> tuple[np.ndarray, posekit.Camera]:
    """The layout seen from ``cam2world``; ``moved`` shifts tags (world metres) in the scene
    only, so that the layout no longer tells where they are."""
    world2cam = cam2world.inv()
    specs = []
    for t in layout:
        shift = (moved or {}).get(t.id, np.zeros(3))
        tag2cam = world2cam * Transform(t.tag2world.R, t.tag2world.t + shift)
        specs.append(TagSpec(t.family, t.id, t.size, as_mat3(tag2cam.R), as_vec3(tag2cam.t)))
    spec = SceneSpec(
        1280,
        720,
        CAMERA,
        tuple(specs),
        seed=seed,
        blur_sigma=0.8,
        noise_sigma=3.0,
        blur_first=BLUR_FIRST[0],
    )
    image, _ = render_scene(spec)
    return image, spec.camera_model()


def moved_tag(scenes: int) -> None:
    """Case 2: the same kind of boards, one tag moved 20 cm in the scene (not in the layout)."""
    rng = np.random.default_rng(4)
    dropped, only, errors = [], [], []
    for s in range(scenes):
        layout = board_layout(int(rng.integers(4, 13)), rng)
        cam2world = random_camera(rng)
        victim = int(rng.integers(0, len(layout)))
        # Off the wall (towards the camera), so that the moved tag is drawn over the others,
        # not hidden behind them; it may cover a neighbour.
        direction = rng.normal(size=3)
        direction[2] = abs(direction[2])
        shift = 0.2 * direction / np.linalg.norm(direction)
        image, camera = render(layout, cam2world, seed=500 + s, moved={victim: shift})
        dets = posekit.detect(image, camera=camera, tag_size=SIZE)
        if victim not in [d.id for d in dets]:
            continue
        located = locate_camera(dets, camera, layout)
        dropped.append(("tag36h11", victim) in located.dropped)
        only.append(located.dropped == (("tag36h11", victim),))
        errors.append(scene_errors(located, dets, layout, cam2world))
    print(
        f"2. one tag of each board moved 20 cm in the scene, {len(dropped)} scenes where it is seen"
    )
    print(
        f"   the moved tag dropped in {np.mean(dropped):.3f} of them, and no other tag with it "
        f"in {np.mean(only):.3f} (a tag the moved one covers may go too)"
    )
    print_errors(errors)


def boards(scenes: int) -> None:
    rng = np.random.default_rng(1)
    errors, used = [], []
    for s in range(scenes):
        layout = board_layout(int(rng.integers(4, 13)), rng)
        cam2world = random_camera(rng)
        image, camera = render(layout, cam2world, seed=s)
        dets = posekit.detect(image, camera=camera, tag_size=SIZE)
        located = locate_camera(dets, camera, layout)
        errors.append(scene_errors(located, dets, layout, cam2world))
        used.append(len(located.used))
    print(f"1. boards of 4-12 tags, {scenes} scenes (median {np.median(used):.0f} tags used):")
    print_errors(errors, " (target >= 3)", " (target >= 2)")


def scene_errors(
    located: CameraLocation, dets: list[Detection], layout: Layout, cam2world: Transform
) -> tuple[float, float, float, float]:
    """Rotation (deg) and position (m) errors of the joint pose and of the best single tag."""
    singles = [layout[(d.family, d.id)].tag2world * posed(d).cam2tag for d in dets]
    return (
        deg(located.cam2world.R, cam2world.R),
        float(np.linalg.norm(located.cam2world.t - cam2world.t)),
        min(deg(c.R, cam2world.R) for c in singles),
        min(float(np.linalg.norm(c.t - cam2world.t)) for c in singles),
    )


def print_errors(
    errors: list[tuple[float, float, float, float]], rot_target: str = "", pos_target: str = ""
) -> None:
    """The medians of :func:`scene_errors` over the scenes, and their ratios."""
    jr, jp, sr, sp = np.median(np.array(errors), axis=0)
    print(f"   joint: rotation {jr:.4f} deg, position {jp * 1000:.2f} mm")
    print(f"   best single tag: rotation {sr:.4f} deg, position {sp * 1000:.2f} mm")
    print(
        f"   ratio single / joint: rotation {sr / jr:.2f}x{rot_target}, "
        f"position {sp / jp:.2f}x{pos_target}"
    )


def covariance(renders: int) -> None:
    rng = np.random.default_rng(2)
    layout = board_layout(8, rng)
    cam2world = random_camera(rng)
    inside_rot, inside_pos, errors, sigmas = [], [], [], []
    for seed in range(renders):
        image, camera = render(layout, cam2world, seed=1000 + seed)
        located = locate_camera(posekit.detect(image, camera=camera, tag_size=SIZE), camera, layout)
        rot = Rotation.from_matrix(located.cam2world.R @ cam2world.R.T).as_rotvec()
        sigma = np.sqrt(np.diag(located.covariance))
        inside_rot.append(np.abs(rot) <= 2 * sigma[:3])
        inside_pos.append(np.abs(located.cam2world.t - cam2world.t) <= 2 * sigma[3:])
        errors.append(np.concatenate([rot, located.cam2world.t - cam2world.t]))
        sigmas.append(sigma)
    r, p = np.mean(inside_rot, axis=0), np.mean(inside_pos, axis=0)
    print(f"3. covariance over {renders} noisy renders of one 8-tag scene: share within 2 sigma")
    print(
        f"   rotation about x, y, z: {r.round(3).tolist()}; position x, y, z: "
        f"{p.round(3).tolist()} (about 0.95 expected)"
    )
    spread = np.std(errors, axis=0) / np.mean(sigmas, axis=0)
    bias = np.mean(errors, axis=0) / np.std(errors, axis=0)
    print(
        f"   observed std / reported sigma per axis: {spread.round(2).tolist()}; "
        f"mean error / std: {bias.round(2).tolist()}"
    )


#: The 95.45 % point (2 sigma) of a chi-square of 3 degrees of freedom.
CHI2_3_2SIGMA = 8.0249


def small_boards(scenes: int, blur_first: bool) -> None:
    """Case 5 on renders that blur the integrated pixels (``blur_first`` False, as the
    presets render) or that blur before the pixels integrate, as a lens does."""
    was, BLUR_FIRST[0] = BLUR_FIRST[0], blur_first
    try:
        _small_boards(
            scenes, "blurred before the pixels integrate" if blur_first else "pixels blurred"
        )
    finally:
        BLUR_FIRST[0] = was


def _small_boards(scenes: int, render_name: str) -> None:
    rng = np.random.default_rng(5)
    size = 0.10
    tags = [
        {
            "id": i,
            "center": [(i % 3 - 1) * 0.15, (i // 3 - 1) * 0.15, 0.0],
            "quat_xyzw": [0, 0, 0, 1],
        }
        for i in range(9)
    ]
    layout = Layout.from_dict({"size": size, "tags": tags})
    rows = []  # (cell px, inside, error along the line of sight / sigma, lateral m2 / 2)
    for s in range(scenes):
        distance = rng.uniform(1.0, 3.5)
        off, azimuth = np.radians(rng.uniform(0.0, 60.0)), rng.uniform(0.0, 2 * np.pi)
        position = distance * np.array(
            [np.sin(off) * np.cos(azimuth), np.sin(off) * np.sin(azimuth), np.cos(off)]
        )
        z = -position / distance  # looking at the board's centre, image up along world y
        y = -(np.array([0.0, 1.0, 0.0]) - z[1] * z)
        y /= np.linalg.norm(y)
        turn = Rotation.from_euler("xyz", rng.uniform(-5, 5, 3), degrees=True).as_matrix()
        cam2world = Transform(np.column_stack([np.cross(y, z), y, z]) @ turn, position)
        image, camera = render(layout, cam2world, seed=5000 + s)
        dets = posekit.detect(image, camera=camera, tag_size=size, refine=REFINE[0])
        if len(dets) < 2:
            continue
        located = locate_camera(dets, camera, layout)
        error = located.cam2world.t - position
        C = located.covariance[3:, 3:]
        sight = position / distance
        across = np.linalg.svd(np.eye(3) - np.outer(sight, sight))[0][:, :2]
        lateral = across.T @ error
        rows.append(
            (
                CAMERA.fx * size / distance / 8,
                float(error @ np.linalg.solve(C, error)) <= CHI2_3_2SIGMA,
                float(error @ sight / np.sqrt(sight @ C @ sight)),
                float(lateral @ np.linalg.solve(across.T @ C @ across, lateral)) / 2,
            )
        )
    table = np.array(rows)
    print(
        f"5. 3x3 boards of {size:g} m tags at 1-3.5 m, up to 60 deg off the normal, {len(table)} "
        f"scenes ({render_name}): camera position within its 2-sigma region in "
        f"{table[:, 1].mean():.3f} (target 0.90-0.99)"
    )
    for low, high in ((0.0, 4.5), (4.5, 6.0), (6.0, np.inf)):
        part = table[(table[:, 0] >= low) & (table[:, 0] < high)]
        if len(part):
            print(
                f"   cells {low:g}-{high:g} px: {len(part)} scenes, within {part[:, 1].mean():.3f};"
                f" error along the line of sight / sigma: mean {part[:, 2].mean():.2f}, std "
                f"{part[:, 2].std():.2f}; lateral Mahalanobis^2 per dof {part[:, 3].mean():.2f}"
            )


def body(scenes: int) -> None:
    rng = np.random.default_rng(3)
    plain, shaped, per_tag = [], [], []
    on_body = {0: [0.0, 0.0, 0.0], 1: [0.5, 0.0, 0.0], 2: [0.0, 0.5, 0.0]}
    arm = Layout.from_dict(
        {"bodies": [{"name": "arm", "origin": 0, "nose": 1, "side": 2, "points": on_body}]}
    ).bodies["arm"]
    for s in range(scenes):
        R = (
            np.diag([1.0, -1.0, -1.0])
            @ Rotation.from_euler("xyz", rng.uniform(-35, 35, 3), degrees=True).as_matrix()
        )
        body2cam = Transform(R, np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.1, 0.1), 3.0]))
        specs = []
        for i, point in on_body.items():
            tag2cam = body2cam * Transform(np.eye(3), np.array(point) - [0.25, 0.25, 0.0])
            specs.append(TagSpec("tag36h11", i, SIZE, as_mat3(tag2cam.R), as_vec3(tag2cam.t)))
        spec = SceneSpec(1280, 720, CAMERA, tuple(specs), seed=s, blur_sigma=0.8, noise_sigma=3.0)
        image, _ = render_scene(spec)
        camera = spec.camera_model()
        dets = posekit.detect(image, camera=camera, tag_size=SIZE)
        if len(dets) < 3:
            continue
        plain.append(deg(body_orientation(dets, origin=0, nose=1, side=2).as_matrix(), R))
        shaped.append(deg(body_orientation(dets, body=arm, camera=camera).as_matrix(), R))
        per_tag.append([deg(posed(d).tag2cam.R, R) for d in dets])
    tags = np.median(np.array(per_tag), axis=0)
    print(f"4. three tags 0.5 m apart at 3 m, {len(plain)} scenes: median error")
    print(
        f"   from positions fitted to the body's declared shape {np.median(shaped):.4f} deg; "
        f"from the positions as measured {np.median(plain):.4f} deg"
    )
    print(f"   each tag's own rotation {', '.join(f'{v:.4f}' for v in tags)} deg")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=40)
    parser.add_argument("--noise-renders", type=int, default=200)
    parser.add_argument("--board-scenes", type=int, default=200)
    parser.add_argument(
        "--blur-first",
        action="store_true",
        help="render cases 1-4 with SceneSpec.blur_first (the lens blurs before the pixels "
        "integrate); case 5 runs both ways",
    )
    parser.add_argument(
        "--refine",
        choices=REFINE_MODES,
        default="edges",
        help="corner refinement of case 5 (the board coverage), as posekit detect --refine",
    )
    parser.add_argument(
        "--only-boards", action="store_true", help="run case 5 alone (the board coverage)"
    )
    args = parser.parse_args()
    BLUR_FIRST[0] = args.blur_first
    REFINE[0] = args.refine
    if not args.only_boards:
        boards(args.scenes)
        moved_tag(args.scenes)
        covariance(args.noise_renders)
        body(args.scenes)
    for blur_first in (False, True):
        small_boards(args.board_scenes, blur_first)


if __name__ == "__main__":
    main()
