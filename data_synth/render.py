"""Render scenes of tags with exact ground truth.

Each output pixel is the mean of ``supersample**2`` samples on a regular grid inside it (not
jittered): a pixel's coverage by an edge is exact to one sample, and along an edge those steps
average out (raising ``supersample`` from 4 to 32 moved no corner of a test tag, found by the
AprilTag library or by posekit, by more than 0.001 px). A sample at distorted pixel ``(u, v)``
is undistorted with the camera's own model, cast onto the tag plane through the inverse
homography, and looked up in the tag's cells. Texture coordinates are edge-based: the tag's
cell ``k`` spans ``[k, k + 1]`` cell widths, so the detection corners lie on cell edges, never
on cell centres. Pixel centres are on integer coordinates (OpenCV's convention,
``docs/conventions.md``).

Blur: by default the rendered pixels are blurred (``cv2.GaussianBlur``). That is a discrete
convolution of a signal that is not band-limited, so an edge's blurred profile depends on
where the edge falls within its pixel: an edge along a pixel row or column is fitted up to
0.03 px off at blur 0.6-0.8 (0.014 px at 1.5), periodically with its sub-pixel phase; tilted
edges sweep every phase and average it out. A lens blurs before the pixels integrate, and
``SceneSpec.blur_first`` renders that way (:func:`_blurred_first`; the same fronto edge is
then within 0.004 px at every phase), at the same cost. The presets, and the
thresholds in tests/regression, still use the default. posekit's corner covariance holds
the phase's error per side (``posekit.refine.PHASE_ERROR_PX``), as a camera's own filters
of its integrated pixels make it too.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np
import numpy.typing as npt

from data_synth.spec import SceneSpec, TagSpec
from posekit.camera import Camera
from posekit.errors import InvalidInputError
from posekit.families import get_family, printed_cells
from posekit.orientation import Orientation

__all__ = ["TagTruth", "marker_cells", "render_scene", "tag_corners_3d"]

FloatArray = npt.NDArray[np.float64]

#: Sub-pixel samples rendered at once (whole rows of them, at least one). Each array of a chunk
#: is then 256 KiB, and glibc's malloc reuses them from chunk to chunk; at 64 rows a chunk (up
#: to 4 MiB an array) it served them from fresh pages, about 50 000 page faults and half the
#: time of a scene (occluded, standard: 2.0 -> 1.1-1.4 s for four scenes, same bytes).
_SAMPLES_PER_CHUNK = 1 << 15


@dataclass(frozen=True)
class TagTruth:
    """Ground truth of one rendered tag (camera frame, posekit's conventions)."""

    family: str
    id: int
    size: float
    R: FloatArray
    t: FloatArray
    corners: FloatArray  # (4, 2): TL, TR, BR, BL as printed upright, OpenCV pixel convention
    visible_fraction: float
    nose: FloatArray  # tag2cam applied to (s/2, 0, 0), relative to the tag centre
    side: FloatArray  # tag2cam applied to (0, s/2, 0), relative to the tag centre
    abdfgh: FloatArray

    def as_dict(self) -> dict[str, object]:
        return {
            "family": self.family,
            "id": self.id,
            "size": self.size,
            "tag2cam": {"R": self.R.tolist(), "t": self.t.tolist()},
            "corners": self.corners.tolist(),
            "nose": self.nose.tolist(),
            "side": self.side.tolist(),
            "abdfgh": self.abdfgh.tolist(),
            "visible_fraction": self.visible_fraction,
        }


def marker_cells(family_name: str, marker_id: int) -> npt.NDArray[np.bool_]:
    """The tag as printed upright, one value per cell (True = white), quiet zone included
    (``posekit.families.printed_cells``)."""
    cells = printed_cells(family_name, marker_id)
    if cells is None:
        raise InvalidInputError(
            f"Expected a family with OpenCV marker images to render, got {family_name!r}."
        )
    return cells


def tag_corners_3d(size: float) -> FloatArray:
    """Detection corners in the tag frame: TL, TR, BR, BL (x right, y up, z out)."""
    h = size / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def _background(spec: SceneSpec, rng: np.random.Generator) -> FloatArray:
    shape = (spec.height, spec.width)
    if spec.background == "flat":
        return np.full(shape, spec.background_gray, dtype=np.float64)
    image = np.zeros(shape, dtype=np.float64)
    for scale, weight in ((64, 0.5), (16, 0.3), (4, 0.2)):
        small = rng.standard_normal((spec.height // scale + 2, spec.width // scale + 2))
        up = cv2.resize(small, (spec.width, spec.height), interpolation=cv2.INTER_CUBIC)
        image += weight * up
    image = spec.background_gray + 35.0 * image / max(image.std(), 1e-9)
    result: FloatArray = np.clip(image, 5.0, 250.0)
    return result


def _project(camera: Camera, tag: TagSpec, points: FloatArray) -> FloatArray:
    cam_points = points @ tag.rotation.T + tag.translation
    return camera.project(cam_points)


def _render_tag(
    image: FloatArray, spec: SceneSpec, camera: Camera, tag: TagSpec, rng: np.random.Generator
) -> None:
    family = get_family(tag.family)
    cells = marker_cells(family.name, tag.id)
    n = family.total_width
    cell = family.cell_size(tag.size)
    half_total = n * cell / 2.0
    values = np.where(cells, spec.white, spec.black).astype(np.float64)

    outline = np.array(
        [
            [x, y, 0.0]
            for x in np.linspace(-half_total, half_total, 9)
            for y in (-half_total, half_total)
        ]
        + [
            [x, y, 0.0]
            for y in np.linspace(-half_total, half_total, 9)
            for x in (-half_total, half_total)
        ]
    )
    if (outline @ tag.rotation.T + tag.translation)[:, 2].min() <= 1e-6:
        return  # part of the tag behind the camera: not rendered
    pix = _project(camera, tag, outline)
    pad = 3.0
    x0 = int(max(0, np.floor(pix[:, 0].min() - pad)))
    x1 = int(min(spec.width - 1, np.ceil(pix[:, 0].max() + pad)))
    y0 = int(max(0, np.floor(pix[:, 1].min() - pad)))
    y1 = int(min(spec.height - 1, np.ceil(pix[:, 1].max() + pad)))
    if x1 < x0 or y1 < y0:
        return

    R, t = tag.rotation, tag.translation
    H = camera.K @ np.column_stack([R[:, 0], R[:, 1], t])
    H_inv = np.linalg.inv(H)
    # Cells padded with NaN (= background) so that samples near the outline mix with it.
    padded = np.full((n + 2, n + 2), np.nan)
    padded[1:-1, 1:-1] = values
    ss = spec.supersample
    offsets = (np.arange(ss) + 0.5) / ss - 0.5
    xs = np.arange(x0, x1 + 1)
    rows = max(1, _SAMPLES_PER_CHUNK // (len(xs) * ss * ss))
    for r0 in range(y0, y1 + 1, rows):
        r1 = min(r0 + rows, y1 + 1)
        ys = np.arange(r0, r1)
        grid_y, grid_x = np.meshgrid(ys, xs, indexing="ij")
        u = grid_x[..., None, None] + offsets[None, None, None, :]
        v = grid_y[..., None, None] + offsets[None, None, :, None]
        u, v = np.broadcast_arrays(u, v)
        samples = np.stack([u, v], -1).reshape(-1, 2)
        ideal = camera.undistort_points(samples) if camera.has_distortion else samples
        sums, weights = _sample_cells(ideal, H_inv, half_total, cell, padded, 1.0 / ss)
        sums = sums.reshape(grid_x.shape + (ss * ss,)).sum(-1)
        weights = weights.reshape(grid_x.shape + (ss * ss,)).sum(-1)
        patch = image[r0:r1, x0 : x1 + 1]
        patch[...] = (sums + (ss * ss - weights) * patch) / (ss * ss)


def _sample_cells(
    ideal: FloatArray,
    H_inv: FloatArray,
    half_total: float,
    cell: float,
    padded: FloatArray,
    footprint_px: float,
) -> tuple[FloatArray, FloatArray]:
    """Box-filtered cell values at ideal pixel positions.

    Each sample stands for a square of ``footprint_px`` pixels; its footprint on the tag plane
    (from the homography's Jacobian) is box-filtered against the cell grid separably: a linear
    ramp across the nearest cell boundary in each tag axis. That makes the sum over a pixel's
    samples an almost exact area integral, with no sampling noise and no bias at edges.
    Returns, per sample, the tag's contribution and the weight it covers (the rest is
    background).
    """
    X = ideal[:, 0] * H_inv[0, 0] + ideal[:, 1] * H_inv[0, 1] + H_inv[0, 2]
    Y = ideal[:, 0] * H_inv[1, 0] + ideal[:, 1] * H_inv[1, 1] + H_inv[1, 2]
    W = ideal[:, 0] * H_inv[2, 0] + ideal[:, 1] * H_inv[2, 1] + H_inv[2, 2]
    front = W > 0
    W = np.where(front, W, 1.0)
    tx, ty = X / W, Y / W
    # d(tx, ty)/d(u, v) of the projective map.
    dtx_du = (H_inv[0, 0] - tx * H_inv[2, 0]) / W
    dtx_dv = (H_inv[0, 1] - tx * H_inv[2, 1]) / W
    dty_du = (H_inv[1, 0] - ty * H_inv[2, 0]) / W
    dty_dv = (H_inv[1, 1] - ty * H_inv[2, 1]) / W
    # Position and footprint in cell units; column c spans [c, c + 1], row r likewise.
    cu = (tx + half_total) / cell
    cv = (half_total - ty) / cell
    fu = np.maximum((np.abs(dtx_du) + np.abs(dtx_dv)) * footprint_px / cell, 1e-9)
    fv = np.maximum((np.abs(dty_du) + np.abs(dty_dv)) * footprint_px / cell, 1e-9)
    ku = np.floor(cu + 0.5)
    kv = np.floor(cv + 0.5)
    au = np.clip((cu - ku) / fu + 0.5, 0.0, 1.0)  # share of the cell at or after boundary ku
    av = np.clip((cv - kv) / fv + 0.5, 0.0, 1.0)
    size = padded.shape[0]
    col_hi = np.clip(ku + 1, 0, size - 1).astype(np.intp)  # padded index of cell ku
    col_lo = np.clip(ku, 0, size - 1).astype(np.intp)  # padded index of cell ku - 1
    row_hi = np.clip(kv + 1, 0, size - 1).astype(np.intp)
    row_lo = np.clip(kv, 0, size - 1).astype(np.intp)
    # The cells flat, NaN (background) as 0 with a mask: one gather a neighbour, not three.
    tag_cells = np.isfinite(padded)
    values = np.where(tag_cells, padded, 0.0).ravel()
    covered = tag_cells.ravel()
    sums = np.zeros(len(ideal))
    weights = np.zeros(len(ideal))
    for rows, wr in ((row_lo, 1.0 - av), (row_hi, av)):
        first = rows * size
        for cols, wc in ((col_lo, 1.0 - au), (col_hi, au)):
            index = first + cols
            w = wr * wc
            w *= covered[index] & front
            sums += w * values[index]
            weights += w
    return sums, weights


def _visible_fraction(spec: SceneSpec, camera: Camera, tag: TagSpec) -> float:
    """Share of a 21x21 grid over the detection square that lands in the image, unoccluded."""
    h = tag.size / 2.0
    g = np.linspace(-h, h, 21)
    grid = np.array([[x, y, 0.0] for y in g for x in g])
    cam_points = grid @ tag.rotation.T + tag.translation
    if cam_points[:, 2].min() <= 0:
        return 0.0
    pix = camera.project(cam_points)
    inside = (
        (pix[:, 0] >= -0.5)
        & (pix[:, 0] <= spec.width - 0.5)
        & (pix[:, 1] >= -0.5)
        & (pix[:, 1] <= spec.height - 0.5)
    )
    for occ in spec.occluders:
        poly = np.array(occ.polygon, dtype=np.float32).reshape(-1, 1, 2)
        for i in np.flatnonzero(inside):
            pt = (float(pix[i, 0]), float(pix[i, 1]))
            if cv2.pointPolygonTest(poly, pt, False) >= 0:
                inside[i] = False
    return float(inside.mean())


def _truth(spec: SceneSpec, camera: Camera, tag: TagSpec) -> TagTruth:
    R, t = tag.rotation, tag.translation
    corners = _project(camera, tag, tag_corners_3d(tag.size))
    nose = R[:, 0] * tag.size / 2.0
    side = R[:, 1] * tag.size / 2.0
    return TagTruth(
        family=get_family(tag.family).name,
        id=tag.id,
        size=tag.size,
        R=R.copy(),
        t=t.copy(),
        corners=corners,
        visible_fraction=_visible_fraction(spec, camera, tag),
        nose=nose,
        side=side,
        abdfgh=Orientation.from_points(nose, side).abdfgh,
    )


#: Pixels per output pixel (each way) of the scene ``blur_first`` blurs.
BLUR_FIRST_SCALE = 4


def _draw(image: FloatArray, spec: SceneSpec, camera: Camera, rng: np.random.Generator) -> None:
    """The tags (far ones first, so that nearer ones are drawn over them) and occluders."""
    for i in sorted(range(len(spec.tags)), key=lambda i: -spec.tags[i].t[2]):
        _render_tag(image, spec, camera, spec.tags[i], rng)
    for occ in spec.occluders:
        poly = np.round(np.array(occ.polygon) * 16).astype(np.int32).reshape(-1, 1, 2)
        cv2.fillPoly(image, [poly], color=float(occ.gray), lineType=cv2.LINE_AA, shift=4)


def _blurred_first(background: FloatArray, spec: SceneSpec, rng: np.random.Generator) -> FloatArray:
    """The scene drawn on a grid ``BLUR_FIRST_SCALE`` times finer (the background repeated
    onto it), blurred there by ``blur_sigma`` output pixels, and area-averaged back: the lens
    blurs, then the pixels integrate. Blurring the output pixels instead (the default) is a
    discrete convolution of a signal that is not band-limited, and moves an edge along a
    pixel row by up to 0.03 px (blur 0.6-0.8) with its sub-pixel phase."""
    k = BLUR_FIRST_SCALE
    cam = spec.camera
    # Output pixel centre x is the fine grid's k x + (k - 1) / 2 (centres on integers).
    fine = replace(
        spec,
        width=spec.width * k,
        height=spec.height * k,
        camera=replace(
            cam,
            fx=cam.fx * k,
            fy=cam.fy * k,
            cx=cam.cx * k + (k - 1) / 2.0,
            cy=cam.cy * k + (k - 1) / 2.0,
        ),
        # As many samples per output pixel as the default: one per fine pixel for 4.
        supersample=max(1, spec.supersample // k),
        occluders=tuple(
            replace(
                o,
                polygon=tuple((x * k + (k - 1) / 2.0, y * k + (k - 1) / 2.0) for x, y in o.polygon),
            )
            for o in spec.occluders
        ),
    )
    image = np.repeat(np.repeat(background, k, axis=0), k, axis=1)
    _draw(image, fine, fine.camera_model(), rng)
    scene = image.astype(np.float32)
    if spec.blur_sigma > 0:
        scene = np.asarray(
            cv2.GaussianBlur(scene, (0, 0), spec.blur_sigma * k, borderType=cv2.BORDER_REFLECT),
            dtype=np.float32,
        )
    small = cv2.resize(scene, (spec.width, spec.height), interpolation=cv2.INTER_AREA)
    return np.asarray(small, dtype=np.float64)


def render_scene(spec: SceneSpec) -> tuple[npt.NDArray[np.uint8], list[TagTruth]]:
    """Render ``spec``: the 8-bit gray image and the ground truth of each tag.

    Deterministic: one spec (seed included) gives byte-identical images.
    """
    rng = np.random.default_rng(spec.seed)
    camera = spec.camera_model()
    image = _background(spec, rng)
    if spec.blur_first:
        image = _blurred_first(image, spec, rng)
    else:
        _draw(image, spec, camera, rng)
    if spec.lighting_gradient or spec.gain != 1.0:
        ramp = (
            np.linspace(-0.5, 0.5, spec.width)[None, :]
            + np.linspace(-0.25, 0.25, spec.height)[:, None]
        )
        image *= spec.gain * (1.0 + spec.lighting_gradient * ramp)
    if spec.blur_sigma > 0 and not spec.blur_first:
        image = np.asarray(
            cv2.GaussianBlur(image, (0, 0), spec.blur_sigma, borderType=cv2.BORDER_REFLECT),
            dtype=np.float64,
        )
    if spec.noise_sigma > 0:
        image = image + rng.standard_normal(image.shape) * spec.noise_sigma
    if spec.sharpen > 0:
        soft = cv2.GaussianBlur(image, (0, 0), spec.sharpen_sigma, borderType=cv2.BORDER_REFLECT)
        image = image + spec.sharpen * (image - soft)
    out = np.clip(np.round(image), 0, 255).astype(np.uint8)
    if spec.jpeg_quality is not None:
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(spec.jpeg_quality)])
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        out = np.asarray(cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE), dtype=np.uint8)
    truths = [_truth(spec, camera, tag) for tag in spec.tags]
    return out, truths
