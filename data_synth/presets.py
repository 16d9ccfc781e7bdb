"""Scene presets spanning what users meet, each a seeded random generator of SceneSpecs."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from data_synth.spec import CameraSpec, Occluder, SceneSpec, TagSpec, as_mat3, as_vec3
from posekit.errors import InvalidInputError
from posekit.families import get_family

__all__ = ["PRESETS", "Preset", "get_preset", "make_scene", "make_scenes"]


@dataclass(frozen=True)
class Preset:
    """Ranges a scene is drawn from."""

    name: str
    description: str
    width: int = 1280
    height: int = 720
    fx: tuple[float, float] = (880.0, 920.0)
    dist: tuple[float, ...] = ()
    model: str = "pinhole"
    families: tuple[str, ...] = ("tag36h11",)
    tag_size: float = 0.16
    tags: tuple[int, int] = (1, 4)  # tags per scene, inclusive
    distance: tuple[float, float] = (0.6, 3.5)
    tilt_deg: tuple[float, float] = (0.0, 60.0)
    blur_sigma: tuple[float, float] = (0.8, 0.8)
    noise_sigma: tuple[float, float] = (3.0, 3.0)
    gain: tuple[float, float] = (1.0, 1.0)
    lighting_gradient: tuple[float, float] = (0.0, 0.3)
    jpeg_quality: tuple[int, int] | None = None
    #: Gray levels of the tag's black and white cells (before gain and lighting).
    black: tuple[float, float] = (20.0, 20.0)
    white: tuple[float, float] = (235.0, 235.0)
    occlusion: bool = False
    #: Unsharp-mask amount (``SceneSpec.sharpen``), and whether the blur is the lens's
    #: (``SceneSpec.blur_first``).
    sharpen: tuple[float, float] = (0.0, 0.0)
    blur_first: bool = False
    min_separation_px: float = 8.0
    extra: dict[str, float] = field(default_factory=dict)


PRESETS: dict[str, Preset] = {
    p.name: p
    for p in (
        Preset(
            "standard",
            "the accuracy scenes: 1280x720, fx ~900, 0.16 m tags at 0.6-3.5 m, "
            "tilt <= 60 deg, noise 3, blur 0.8",
        ),
        Preset(
            "easy",
            "near, mildly tilted tags, little noise",
            distance=(0.6, 1.5),
            tilt_deg=(0.0, 30.0),
            noise_sigma=(1.0, 1.0),
            blur_sigma=(0.6, 0.6),
        ),
        Preset(
            "far",
            "small tags, down to about 15 px across",
            distance=(3.0, 9.0),
            tilt_deg=(0.0, 40.0),
        ),
        Preset(
            "oblique", "steep views, tilt 60-80 deg", distance=(0.6, 2.0), tilt_deg=(60.0, 80.0)
        ),
        Preset(
            "fronto",
            "near-frontal tags: the ambiguous case for a single tag",
            distance=(1.5, 4.0),
            tilt_deg=(0.0, 8.0),
        ),
        Preset(
            "distorted",
            "strong barrel distortion, k1 = -0.3",
            dist=(-0.3, 0.09, 0.0, 0.0, 0.0),
            distance=(0.6, 2.5),
        ),
        Preset(
            "fisheye",
            "equidistant fisheye lens",
            fx=(420.0, 440.0),
            dist=(0.05, -0.01, 0.002, -0.0005),
            model="fisheye",
            distance=(0.5, 1.8),
        ),
        Preset(
            "noisy",
            "low light: dark, gained-up noise",
            gain=(0.3, 0.45),
            noise_sigma=(6.0, 9.0),
            distance=(0.6, 2.5),
        ),
        Preset("jpeg", "JPEG artefacts, quality 50-75", jpeg_quality=(50, 75), distance=(0.6, 2.5)),
        Preset("occluded", "tags partly covered", occlusion=True, distance=(0.6, 2.0)),
        Preset(
            "crowded",
            "30+ small tags in one view",
            tags=(30, 36),
            tag_size=0.08,
            distance=(0.8, 2.2),
            min_separation_px=4.0,
        ),
        Preset(
            "aruco",
            "ArUco dictionaries",
            families=("DICT_4X4_50", "DICT_6X6_250"),
            distance=(0.6, 2.5),
        ),
        Preset(
            "tag16h5",
            "FRC 2023's weak family: tag16h5 at 0.6-5 m, tilt <= 60 deg",
            families=("tag16h5",),
            distance=(0.6, 5.0),
        ),
        Preset(
            "small",
            "small tags as real photos show them: sides 15-60 px, tilt <= 70 deg, half "
            "the contrast, an illumination ramp, JPEG quality 80",
            tags=(3, 8),
            tag_size=0.06,
            distance=(0.9, 3.6),
            tilt_deg=(0.0, 70.0),
            black=(60.0, 80.0),
            white=(165.0, 185.0),
            lighting_gradient=(0.3, 0.5),
            jpeg_quality=(80, 80),
        ),
        Preset(
            "photo",
            "small tags as the shared real photos show them: sides 13-40 px, a sharp lens, "
            "the camera's sharpening (halos of 4-17 % of the step), JPEG quality 75-90, an "
            "illumination ramp",
            tags=(3, 8),
            tag_size=0.06,
            distance=(1.35, 4.2),
            tilt_deg=(0.0, 60.0),
            blur_sigma=(0.4, 0.7),
            noise_sigma=(2.0, 4.0),
            black=(20.0, 50.0),
            white=(190.0, 235.0),
            lighting_gradient=(0.0, 0.3),
            jpeg_quality=(75, 90),
            sharpen=(0.5, 2.0),
            blur_first=True,
        ),
        Preset(
            "negatives",
            "no tags: textures and 20-60 random dark and light quads (ghost-tag bait)",
            tags=(0, 0),
            extra={"clutter": 40.0},
        ),
    )
}


def get_preset(name: str) -> Preset:
    if name not in PRESETS:
        raise InvalidInputError(f"Expected preset to be one of {', '.join(PRESETS)}, got {name!r}.")
    return PRESETS[name]


def _uniform(rng: np.random.Generator, bounds: tuple[float, float]) -> float:
    lo, hi = bounds
    return float(lo if hi <= lo else rng.uniform(lo, hi))


def _tag_rotation(rng: np.random.Generator, to_camera: np.ndarray, tilt: float) -> np.ndarray:
    """tag2cam rotation whose z axis (out of the face) is ``tilt`` rad off ``to_camera``."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(to_camera[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(to_camera, helper)
    u /= np.linalg.norm(u)
    v = np.cross(to_camera, u)
    az = rng.uniform(0, 2 * np.pi)
    z = np.cos(tilt) * to_camera + np.sin(tilt) * (np.cos(az) * u + np.sin(az) * v)
    helper = np.array([0.0, -1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    spin = rng.uniform(-np.pi, np.pi)
    x, y = np.cos(spin) * x + np.sin(spin) * y, -np.sin(spin) * x + np.cos(spin) * y
    return np.column_stack([x, y, z])


def make_scene(preset: Preset | str, seed: int) -> SceneSpec:
    """Draw one scene of a preset; the same (preset, seed) always gives the same scene."""
    p = get_preset(preset) if isinstance(preset, str) else preset
    rng = np.random.default_rng([seed, sum(map(ord, p.name))])
    fx = _uniform(rng, p.fx)
    cam = CameraSpec(
        fx=fx,
        fy=fx * rng.uniform(0.998, 1.002),
        cx=(p.width - 1) / 2.0 + rng.uniform(-8, 8),
        cy=(p.height - 1) / 2.0 + rng.uniform(-6, 6),
        dist=p.dist,
        model=p.model,
    )
    camera = cam.to_camera(p.width, p.height)
    n_tags = int(rng.integers(p.tags[0], p.tags[1] + 1))
    placed: list[tuple[np.ndarray, float]] = []
    tags: list[TagSpec] = []
    used_ids: set[tuple[str, int]] = set()
    attempts = 0
    while len(tags) < n_tags and attempts < 400:
        attempts += 1
        family = p.families[int(rng.integers(len(p.families)))]
        fam = get_family(family)
        distance = _uniform(rng, p.distance)
        # A pixel for the centre, then the ray through it (undistorted for the ray).
        margin = 0.08
        pixel = np.array(
            [rng.uniform(margin, 1 - margin) * p.width, rng.uniform(margin, 1 - margin) * p.height]
        )
        ideal = camera.undistort_points(pixel)
        ray = np.linalg.solve(camera.K, np.append(ideal, 1.0))
        ray /= np.linalg.norm(ray)
        t = distance * ray
        tilt = np.deg2rad(_uniform(rng, p.tilt_deg))
        R = _tag_rotation(rng, -ray, tilt)
        total = p.tag_size * fam.total_width / fam.width_at_border
        corners = np.array([[sx, sy, 0.0] for sx in (-1, 1) for sy in (-1, 1)]) * total / 2
        cam_pts = corners @ R.T + t
        if cam_pts[:, 2].min() < 0.15:
            continue
        pix = camera.project(cam_pts)
        if (
            pix[:, 0].min() < 2
            or pix[:, 1].min() < 2
            or pix[:, 0].max() > p.width - 3
            or pix[:, 1].max() > p.height - 3
        ):
            continue
        centre = pix.mean(axis=0)
        radius = float(np.linalg.norm(pix - centre, axis=1).max())
        if any(np.linalg.norm(centre - c) < radius + r + p.min_separation_px for c, r in placed):
            continue
        max_id = {"tag16h5": 30, "DICT_4X4_50": 50}.get(fam.name, 250)
        tag_id = int(rng.integers(max_id))
        if (fam.name, tag_id) in used_ids:
            continue
        used_ids.add((fam.name, tag_id))
        placed.append((centre, radius))
        tags.append(TagSpec(fam.name, tag_id, p.tag_size, as_mat3(R.tolist()), as_vec3(t.tolist())))
    occluders: tuple[Occluder, ...] = ()
    if p.extra.get("clutter"):
        occluders = tuple(_clutter(rng, p, int(p.extra["clutter"])))
    if p.occlusion and placed:
        polys = []
        for centre, radius in placed:
            angle = rng.uniform(0, 2 * np.pi)
            direction = np.array([np.cos(angle), np.sin(angle)])
            offset = centre + direction * radius * rng.uniform(0.55, 0.9)
            normal = np.array([-direction[1], direction[0]])
            size = radius * 1.2
            quad = [
                offset + normal * size,
                offset + normal * size + direction * size,
                offset - normal * size + direction * size,
                offset - normal * size,
            ]
            polys.append(Occluder(tuple(tuple(map(float, q)) for q in quad), 40.0))  # type: ignore[misc]
        occluders = tuple(polys)
    jpeg = (
        None
        if p.jpeg_quality is None
        else int(rng.integers(p.jpeg_quality[0], p.jpeg_quality[1] + 1))
    )
    return SceneSpec(
        width=p.width,
        height=p.height,
        camera=cam,
        tags=tuple(tags),
        seed=int(rng.integers(2**31)),
        lighting_gradient=_uniform(rng, p.lighting_gradient),
        gain=_uniform(rng, p.gain),
        blur_sigma=_uniform(rng, p.blur_sigma),
        noise_sigma=_uniform(rng, p.noise_sigma),
        jpeg_quality=jpeg,
        black=_uniform(rng, p.black),
        white=_uniform(rng, p.white),
        occluders=occluders,
        # Drawn last: the scenes of presets without it are as they were.
        sharpen=_uniform(rng, p.sharpen),
        blur_first=p.blur_first,
    )


def _clutter(rng: np.random.Generator, p: Preset, mean: int) -> list[Occluder]:
    """Random convex quads, 8-160 px, of random gray: square-ish shapes a detector tries."""
    quads = []
    for _ in range(int(rng.integers(mean // 2, 3 * mean // 2 + 1))):
        centre = rng.uniform([0, 0], [p.width, p.height])
        size = rng.uniform(8.0, 160.0)
        angle = rng.uniform(0, np.pi / 2)
        aspect = rng.uniform(0.6, 1.6)
        corners = []
        for k in range(4):
            a = angle + k * np.pi / 2 + rng.uniform(-0.15, 0.15)
            r = size / 2 * (aspect if k % 2 else 1.0)
            corners.append(tuple(map(float, centre + r * np.array([np.cos(a), np.sin(a)]))))
        gray = float(rng.choice([rng.uniform(0, 60), rng.uniform(180, 255)]))
        quads.append(Occluder(tuple(corners), gray))  # type: ignore[arg-type]
    return quads


def make_scenes(preset: Preset | str, count: int, seed: int = 0) -> list[SceneSpec]:
    """``count`` scenes of a preset, seeded."""
    return [make_scene(preset, seed * 100003 + i) for i in range(count)]


def with_supersample(spec: SceneSpec, supersample: int) -> SceneSpec:
    return replace(spec, supersample=supersample)
