"""Maps: every tag's pose in one world frame, solved from photos with the cameras' poses.

:func:`solve_map` (and :func:`map_layout`, its layout alone) works in three steps:

1. **A graph of tag-to-tag transforms.** Every image that sees two tags gives their relative
   pose four ways (each tag's two IPPE solutions). Over all images that see a pair, the
   candidate with the most images agreeing within :data:`AGREEMENT_DEG` is that pair's
   transform, averaged over the agreeing images. A flipped single-tag pose is outvoted by the
   images that see the pair from elsewhere.
2. **The initialisation.** The tags are chained along the pair transforms with the most
   agreeing images (a maximum spanning tree), from the origin tag or the fixed tags of a
   partial layout. Each image's camera is then located on the tags chained so far
   (:func:`~posekit.locate.locate_camera`). Tags that no chain reaches form groups of their
   own. Each group is reported by name and left unmapped.
3. **One bundle adjustment.** Every corner of every image, over every tag pose and camera pose
   at once, with a Huber loss, each corner weighted by its covariance
   (``Detection.corner_covariance``), in undistorted pixels, so that pinhole and fisheye
   lenses are alike. The origin tag (or the partial layout's tags) stays fixed and fixes the
   frame. Two solvers reach the same optimum (``solver=``):

   - ``"lm"`` (the default): Levenberg-Marquardt with analytic Jacobians and the cameras
     eliminated from the normal equations (a Schur complement, so a step solves for the tags
     alone).
   - ``"least_squares"``: ``scipy.optimize.least_squares`` (trust-region reflective, its
     Huber loss) over the tags, every camera solved for the tags at each evaluation
     (variable projection), with an analytic Jacobian that is sparse by image. On a 200-view
     room walk the two maps differ by 3 nm and the fit's chi-square agrees to 7 digits; it
     took 10.4 s against 2.0 s, most of it in the trust-region solver's SVD of the dense
     Jacobian (``bench/map.py``, 500 views with detection: 28.9 s against 16.3 s). Over
     the tags and cameras together ``least_squares`` does not converge at this size: with
     ``jac_sparsity`` (finite differences), 200 evaluations on 80 views ended at chi-square
     per degree of freedom 27; with the analytic sparse Jacobian and LSMR, 500 evaluations on
     200 views ended at 9.3, where the optimum is 1.75. With the cameras projected out, LSMR
     still stopped short (200 evaluations, 2.5), so the Jacobian goes to the exact
     trust-region solver dense (9600 x 174 there).

Each tag's covariance comes from the solve: the Gauss-Newton inverse with the cameras
eliminated (a Schur complement). Each tag's corner covariances are first scaled by what its
own residuals show (variance components), then grown by how much its residuals repeat from
one image to the next (:func:`serial_inflation`): neighbouring views of a walk share their
corner errors, and counting them as independent made the sigmas too small (``bench/map.py``:
per-axis 2-sigma coverage of positions 0.920 pooled over 16 noise renders of a 200-view walk,
0.448-1.0 per render; with the inflation 0.962, 0.701-1.0; over 16 renders of other seeds
0.909 and 0.973). It is relative to the fixed tags, which define the frame; the errors of
their corners reach the other tags through the cameras and are in it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from scipy.optimize import least_squares
from scipy.sparse import coo_matrix
from scipy.spatial.transform import Rotation

from posekit.camera import Camera
from posekit.detection import Detection
from posekit.errors import InvalidInputError
from posekit.layout import Layout, LayoutTag, TagKey
from posekit.locate import locate_camera
from posekit.pose import corner_covariance_ideal, tag_object_points
from posekit.transform import Transform

__all__ = [
    "AGREEMENT_DEG",
    "HUBER_SIGMA",
    "SOLVERS",
    "MapSolution",
    "map_layout",
    "serial_inflation",
    "solve_map",
]

FloatArray = npt.NDArray[np.float64]

#: Two candidate pair transforms agree when their rotations are this close (degrees) and their
#: translations within :data:`AGREEMENT_SHARE` of the pair's distance.
AGREEMENT_DEG = 3.0
AGREEMENT_SHARE = 0.05
#: The Huber loss's corner: residuals beyond this many standard errors count linearly.
HUBER_SIGMA = 3.0
#: The bundle adjustment's solvers (``solve_map(solver=...)``): posekit's own
#: Levenberg-Marquardt, and ``scipy.optimize.least_squares``.
SOLVERS = ("lm", "least_squares")
#: Levenberg-Marquardt iterations at most (it converges in 5-20), and least_squares's
#: evaluations at most.
MAX_ITERATIONS = 100
#: Rounds of per-tag variance components: each tag's corner covariances scaled by what its
#: own residuals show, and the solve run again.
VARIANCE_ROUNDS = 2
#: The most a tag's corner covariance grows for errors that run on between images
#: (:func:`serial_inflation`).
MAX_INFLATION = 25.0


@dataclass(frozen=True)
class MapSolution:
    """What :func:`solve_map` found.

    Attributes
    ----------
    layout : Layout
        The mapped tags in the world frame, each with its covariance (``LayoutTag.covariance``:
        rotation about world x, y, z in radians, then position in metres).
    initial : Layout
        The initialisation alone: single-tag poses chained along the graph.
    cam2world : dict of int to Transform
        Each located image's camera, by the image's index in the input.
    groups : tuple of tuple of (family, id)
        Tags seen but not connected to the origin (or the fixed tags), one tuple per
        group. They are not mapped.
    sightings : dict
        Images in the solve that see each mapped tag.
    residual_px : dict
        Each mapped tag's RMS corner residual at the solution, in undistorted pixels.
    chi2_dof : float
        The solve's chi-square per degree of freedom (1 where the corner covariances hold).
    images : tuple of str
        The images' names, where the caller gave them (``cam2world``'s keys index them).
    """

    layout: Layout
    initial: Layout
    cam2world: dict[int, Transform]
    groups: tuple[tuple[TagKey, ...], ...]
    sightings: dict[TagKey, int] = field(default_factory=dict)
    residual_px: dict[TagKey, float] = field(default_factory=dict)
    chi2_dof: float = float("nan")
    images: tuple[str, ...] = ()

    def sigma(self, key: TagKey) -> tuple[FloatArray, FloatArray]:
        """A tag's standard deviations: rotation about world x, y, z (degrees) and position
        along them (metres).

        Parameters
        ----------
        key : (family, id)

        Returns
        -------
        (ndarray, ndarray)
            Each of shape (3,).
        """
        covariance = self.layout[key].covariance
        if covariance is None:
            return np.zeros(3), np.zeros(3)
        std = np.sqrt(np.clip(np.diag(covariance), 0.0, None))
        return np.degrees(std[:3]), std[3:]


@dataclass
class _Sighting:
    image: int
    key: TagKey
    size: float
    ideal: FloatArray  # (4, 2) undistorted pixels
    whiten: FloatArray  # (8, 8): residual -> standard errors
    solutions: tuple[Transform, ...]  # tag2cam, best first


def map_layout(
    detections_per_image: Sequence[Sequence[Detection]],
    camera: Camera,
    *,
    origin: TagKey | None = None,
    fixed: Layout | None = None,
    solver: str = "lm",
) -> Layout:
    """Every seen tag's pose in the frame of the ``origin`` tag (or of a ``fixed`` layout).

    Parameters
    ----------
    detections_per_image : sequence of sequences of Detection
        Each image's detections, posed (``Detection.pose``, with each tag's size).
    camera : Camera
        The one camera all images were taken with.
    origin : (family, id), optional
        The tag whose frame is the world's. One of ``origin`` and ``fixed`` is needed.
    fixed : Layout, optional
        Tags whose poses are known; they stay fixed and the others join their frame.
    solver : {"lm", "least_squares"}
        As for :func:`solve_map`.

    Returns
    -------
    Layout
        The mapped tags, each with its covariance (:class:`MapSolution` has the rest).
    """
    return solve_map(detections_per_image, camera, origin=origin, fixed=fixed, solver=solver).layout


def solve_map(
    detections_per_image: Sequence[Sequence[Detection]],
    camera: Camera,
    *,
    origin: TagKey | None = None,
    fixed: Layout | None = None,
    names: Sequence[str] = (),
    solver: str = "lm",
) -> MapSolution:
    """The tags' poses, the cameras' poses and the diagnostics of one map (module docstring).

    Parameters
    ----------
    detections_per_image : sequence of sequences of Detection
        Each image's detections, posed. Detections without a pose, and ids seen twice in one
        image, are left out.
    camera : Camera
        The one camera all images were taken with (pinhole or fisheye).
    origin : (family, id), optional
        The tag whose frame is the world's (x, y in its face, z out of it).
    fixed : Layout, optional
        Known tags instead of (or besides) an origin: they stay fixed.
    names : sequence of str, optional
        The images' names, kept in the solution for reports.
    solver : {"lm", "least_squares"}
        The bundle adjustment: posekit's Levenberg-Marquardt with the cameras eliminated
        (the default), or ``scipy.optimize.least_squares`` over the tags with the cameras
        projected out, which reaches the same optimum at about 5x the solve's time (module
        docstring).

    Returns
    -------
    MapSolution

    Raises
    ------
    InvalidInputError
        If neither ``origin`` nor ``fixed`` is given, no image sees the origin or a fixed
        tag, or ``solver`` is not one of :data:`SOLVERS`.
    """
    if solver not in SOLVERS:
        raise InvalidInputError(
            f"Expected solver to be one of {', '.join(SOLVERS)}, got {solver!r}."
        )
    if origin is None and fixed is None:
        raise InvalidInputError("Expected an origin tag or a fixed layout, got neither.")
    known: dict[TagKey, Transform] = {}
    sizes: dict[TagKey, float] = {}
    if fixed is not None:
        for tag in fixed:
            known[tag.key] = tag.tag2world
            sizes[tag.key] = tag.size
    sightings = _sightings(detections_per_image, camera)
    seen = {s.key for s in sightings}
    if origin is not None and origin not in known:
        if origin not in seen:
            raise InvalidInputError(
                f"Expected the origin tag {origin[0]}:{origin[1]} in at least one image, "
                "got no sighting of it."
            )
        known[origin] = Transform(np.eye(3), np.zeros(3))
    if not seen & set(known):
        raise InvalidInputError("Expected a fixed tag in at least one image, got none.")
    for s in sightings:
        sizes.setdefault(s.key, s.size)

    edges = _pair_transforms(sightings)
    chained, groups = _chain(known, edges, seen)
    initial = _as_layout(chained, sizes, "initial")
    cameras = _locate_all(detections_per_image, camera, initial, sightings)
    used = [s for s in sightings if s.key in chained and s.image in cameras]
    free = [key for key in chained if key not in known]
    solved, solved_cameras, covariance, residual, chi2_dof = _adjust(
        chained, cameras, used, free, camera, solver
    )
    tags = {
        key: LayoutTag(key[0], key[1], sizes[key], pose, covariance.get(key, np.zeros((6, 6))))
        for key, pose in solved.items()
    }
    counts: dict[TagKey, int] = {}
    for s in used:
        counts[s.key] = counts.get(s.key, 0) + 1
    return MapSolution(
        layout=Layout(tags, source="posekit map"),
        initial=initial,
        cam2world={i: w2c.inv() for i, w2c in solved_cameras.items()},
        groups=groups,
        sightings=counts,
        residual_px=residual,
        chi2_dof=chi2_dof,
        images=tuple(names),
    )


def _sightings(
    detections_per_image: Sequence[Sequence[Detection]], camera: Camera
) -> list[_Sighting]:
    out = []
    for image, detections in enumerate(detections_per_image):
        keys = [(d.family, d.id) for d in detections]
        for det, key in zip(detections, keys, strict=True):
            if det.pose is None or keys.count(key) > 1:
                continue
            covariance = corner_covariance_ideal(det, camera)
            whiten = np.linalg.cholesky(np.linalg.inv(covariance)).T  # W^T W = covariance^-1
            solutions = tuple(solution.tag2cam for solution in det.pose.solutions)
            ideal = camera.undistort_points(det.corners)
            out.append(_Sighting(image, key, det.pose.tag_size, ideal, whiten, solutions))
    return out


def _quats(transforms: Sequence[Transform]) -> FloatArray:
    return np.asarray(Rotation.from_matrix(np.stack([t.R for t in transforms])).as_quat())


def _pair_transforms(
    sightings: Sequence[_Sighting],
) -> dict[tuple[TagKey, TagKey], tuple[Transform, int]]:
    """Each co-seen pair (a, b)'s transform ``b2a`` and how many images agree on it."""
    by_image: dict[int, list[_Sighting]] = {}
    for s in sightings:
        by_image.setdefault(s.image, []).append(s)
    candidates: dict[tuple[TagKey, TagKey], list[tuple[int, Transform]]] = {}
    for image, seen in by_image.items():
        seen = sorted(seen, key=lambda s: s.key)
        for i, a in enumerate(seen):
            for b in seen[i + 1 :]:
                found = candidates.setdefault((a.key, b.key), [])
                for sa in a.solutions:
                    for sb in b.solutions:
                        found.append((image, sa.inv() * sb))
    edges = {}
    for pair, found in candidates.items():
        images = np.array([image for image, _ in found])
        quats = _quats([t for _, t in found])
        shifts = np.stack([t.t for _, t in found])
        angle = 2.0 * np.degrees(np.arccos(np.clip(np.abs(quats @ quats.T), 0.0, 1.0)))
        gap = np.linalg.norm(shifts[:, None] - shifts[None], axis=2)
        scale = np.maximum(np.linalg.norm(shifts, axis=1), 1e-3)
        agree = (angle <= AGREEMENT_DEG) & (gap <= AGREEMENT_SHARE * scale[:, None])
        support = [len(set(images[row].tolist())) for row in agree]
        best = int(np.argmax(support))
        members = np.flatnonzero(agree[best])
        # One candidate per image: the one nearest the consensus.
        chosen: dict[int, int] = {}
        for m in members:
            image = int(images[m])
            if image not in chosen or angle[best, m] < angle[best, chosen[image]]:
                chosen[image] = int(m)
        picked = list(chosen.values())
        rotation = Rotation.from_quat(quats[picked]).mean().as_matrix()
        edges[pair] = (Transform(rotation, shifts[picked].mean(0)), len(picked))
    return edges


def _chain(
    known: Mapping[TagKey, Transform],
    edges: Mapping[tuple[TagKey, TagKey], tuple[Transform, int]],
    seen: set[TagKey],
) -> tuple[dict[TagKey, Transform], tuple[tuple[TagKey, ...], ...]]:
    """Tags chained from the known ones along the best-supported pairs (Prim's maximum
    spanning tree), and the groups of seen tags that no chain reaches."""
    chained = dict(known)
    neighbours: dict[TagKey, list[tuple[int, TagKey, Transform]]] = {}
    for (a, b), (b2a, support) in edges.items():
        neighbours.setdefault(a, []).append((support, b, b2a))
        neighbours.setdefault(b, []).append((support, a, b2a.inv()))
    while True:
        best: tuple[int, TagKey, Transform] | None = None
        for key in chained:
            for support, other, other2key in neighbours.get(key, []):
                if other not in chained and (best is None or support > best[0]):
                    best = (support, other, chained[key] * other2key)
        if best is None:
            break
        chained[best[1]] = best[2]
    rest = sorted(seen - set(chained))
    groups: list[tuple[TagKey, ...]] = []
    while rest:
        group, todo = {rest[0]}, [rest[0]]
        while todo:
            for _support, other, _t in neighbours.get(todo.pop(), []):
                if other not in group:
                    group.add(other)
                    todo.append(other)
        groups.append(tuple(sorted(group)))
        rest = [key for key in rest if key not in group]
    return chained, tuple(groups)


def _as_layout(
    poses: Mapping[TagKey, Transform], sizes: Mapping[TagKey, float], source: str
) -> Layout:
    tags = {key: LayoutTag(key[0], key[1], sizes[key], pose) for key, pose in poses.items()}
    return Layout(tags, source=source)


def _locate_all(
    detections_per_image: Sequence[Sequence[Detection]],
    camera: Camera,
    layout: Layout,
    sightings: Sequence[_Sighting],
) -> dict[int, Transform]:
    """``world2cam`` of every image that sees a chained tag."""
    images = sorted({s.image for s in sightings if s.key in layout})
    out = {}
    for image in images:
        located = locate_camera(detections_per_image[image], camera, layout)
        out[image] = located.world2cam
    return out


def _skew(v: FloatArray) -> FloatArray:
    """Cross-product matrices of (..., 3) vectors, (..., 3, 3)."""
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def _huber_terms(r: FloatArray) -> FloatArray:
    """Each whitened residual's Huber cost (its square up to :data:`HUBER_SIGMA`)."""
    a = np.abs(r)
    terms: FloatArray = np.where(a > HUBER_SIGMA, 2.0 * HUBER_SIGMA * a - HUBER_SIGMA**2, a * a)
    return terms


def _huber(r: FloatArray) -> tuple[float, FloatArray]:
    """The Huber cost of whitened residuals and the weights that make least squares of them
    take its step (iteratively reweighted)."""
    a = np.abs(r)
    weight = np.where(a > HUBER_SIGMA, HUBER_SIGMA / np.maximum(a, 1e-300), 1.0)
    return float(_huber_terms(r).sum()), weight


class _Problem:
    """The bundle adjustment's arrays: per sighting, its tag (free index or fixed), camera,
    corners in the tag frame, what was seen and its whitening."""

    def __init__(
        self,
        tags: Mapping[TagKey, Transform],
        cameras: Mapping[int, Transform],
        sightings: Sequence[_Sighting],
        free: Sequence[TagKey],
        camera: Camera,
    ) -> None:
        self.free = list(free)
        tag_index = {key: i for i, key in enumerate(self.free)}
        self.images = sorted(cameras)
        cam_index = {image: i for i, image in enumerate(self.images)}
        self.K = camera.K
        self.obs_tag = np.array([tag_index.get(s.key, -1) for s in sightings])
        self.obs_cam = np.array([cam_index[s.image] for s in sightings])
        self.objects = np.stack([tag_object_points(s.size) for s in sightings])  # (n, 4, 3)
        self.ideal = np.stack([s.ideal for s in sightings])  # (n, 4, 2)
        self.whiten = np.stack([s.whiten for s in sightings])  # (n, 8, 8)
        self.fixed_R = np.stack([tags[s.key].R for s in sightings])
        self.fixed_t = np.stack([tags[s.key].t for s in sightings])
        self.tag_R = np.stack([tags[k].R for k in self.free]).reshape(-1, 3, 3)
        self.tag_t = np.stack([tags[k].t for k in self.free]).reshape(-1, 3)
        self.cam_R = np.stack([cameras[i].R for i in self.images])
        self.cam_t = np.stack([cameras[i].t for i in self.images])

    @property
    def n_tags(self) -> int:
        return len(self.free)

    def _tag_poses(self, tag_R: FloatArray, tag_t: FloatArray) -> tuple[FloatArray, FloatArray]:
        free = self.obs_tag >= 0
        R, t = self.fixed_R.copy(), self.fixed_t.copy()
        R[free], t[free] = tag_R[self.obs_tag[free]], tag_t[self.obs_tag[free]]
        return R, t

    def residuals(
        self, tag_R: FloatArray, tag_t: FloatArray, cam_R: FloatArray, cam_t: FloatArray
    ) -> FloatArray:
        """Whitened residuals, (n, 8)."""
        R, t = self._tag_poses(tag_R, tag_t)
        world = np.einsum("nij,nkj->nki", R, self.objects) + t[:, None]
        cam = np.einsum("nij,nkj->nki", cam_R[self.obs_cam], world) + cam_t[self.obs_cam][:, None]
        projected = cam @ self.K.T
        error = (projected[..., :2] / projected[..., 2:] - self.ideal).reshape(-1, 8)
        whitened: FloatArray = np.einsum("nij,nj->ni", self.whiten, error)
        return whitened

    def _projection(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """At the current poses: each sighting's tag rotation (n, 3, 3), its corners in the
        world and rotated into the camera (n, 4, 3 each), and d(u, v)/d(camera point)
        (n, 4, 2, 3)."""
        R, t = self._tag_poses(self.tag_R, self.tag_t)
        Rc, tc = self.cam_R[self.obs_cam], self.cam_t[self.obs_cam]
        world = np.einsum("nij,nkj->nki", R, self.objects) + t[:, None]  # (n, 4, 3)
        rotated = np.einsum("nij,nkj->nki", Rc, world)  # Rc w
        cam = rotated + tc[:, None]
        x, y, z = cam[..., 0], cam[..., 1], cam[..., 2]
        K = self.K
        dproj = np.zeros(cam.shape[:2] + (2, 3))
        dproj[..., 0, 0] = K[0, 0] / z
        dproj[..., 0, 1] = K[0, 1] / z
        dproj[..., 0, 2] = -(K[0, 0] * x + K[0, 1] * y) / z**2
        dproj[..., 1, 1] = K[1, 1] / z
        dproj[..., 1, 2] = -K[1, 1] * y / z**2
        return R, world, rotated, dproj

    def camera_jacobian(self) -> FloatArray:
        """Whitened Jacobians in the cameras' parameters alone, (n, 8, 6)."""
        _R, _world, rotated, dproj = self._projection()
        # Camera: p = exp(d) Rc w + tc  ->  dp/dd = -[Rc w]x, dp/dtc = I.
        d_cam = np.concatenate(
            [-_skew(rotated), np.broadcast_to(np.eye(3), rotated.shape + (3,))], axis=-1
        )
        J_cam = np.einsum("nkab,nkbc->nkac", dproj, d_cam).reshape(-1, 8, 6)
        whitened: FloatArray = np.einsum("nij,njk->nik", self.whiten, J_cam)
        return whitened

    def jacobians(self) -> tuple[FloatArray, FloatArray]:
        """Whitened Jacobians at the current poses: (n, 8, 6) in the tag's parameters
        (rotation in its own frame, position in the world) and (n, 8, 6) in the camera's
        (rotation about the camera's axes, position)."""
        R, world, _rotated, dproj = self._projection()
        # Tag: w = Rt exp(d) X + tt  ->  dw/dd = -Rt [X]x, dw/dtt = I; dp/dw = Rc.
        d_world = np.concatenate(
            [
                -np.einsum("nij,nkjl->nkil", R, _skew(self.objects)),
                np.broadcast_to(np.eye(3), world.shape + (3,)),
            ],
            axis=-1,
        )
        d_tag = np.einsum("nij,nkjl->nkil", self.cam_R[self.obs_cam], d_world)
        J_tag = np.einsum("nkab,nkbc->nkac", dproj, d_tag).reshape(-1, 8, 6)
        return np.einsum("nij,njk->nik", self.whiten, J_tag), self.camera_jacobian()

    def camera_system(
        self, J_cam: FloatArray, weight: FloatArray, r: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """Each camera's weighted normal matrix (n_c, 6, 6) and gradient (n_c, 6)."""
        wJ_cam = J_cam * weight[..., None]
        V = np.zeros((len(self.images), 6, 6))
        g = np.zeros((len(self.images), 6))
        np.add.at(V, self.obs_cam, np.einsum("nji,njk->nik", wJ_cam, J_cam))
        np.add.at(g, self.obs_cam, np.einsum("nji,nj->ni", wJ_cam, r))
        return V, g

    def solve_cameras(self, iterations: int, tolerance: float = 1e-8) -> FloatArray:
        """Every camera's pose for the current tags (Gauss-Newton, Huber-reweighted, each
        camera on its own), from where they are; the whitened residuals at the end."""
        for _ in range(iterations):
            r = self.residuals(self.tag_R, self.tag_t, self.cam_R, self.cam_t)
            _cost, weight = _huber(r)
            V, g = self.camera_system(self.camera_jacobian(), weight, r)
            d = -np.linalg.solve(V + 1e-12 * np.eye(6), g[..., None])[..., 0]
            self.cam_R = Rotation.from_rotvec(d[:, :3]).as_matrix() @ self.cam_R
            self.cam_t = self.cam_t + d[:, 3:]
            if np.abs(d).max() < tolerance:
                break
        out: FloatArray = self.residuals(self.tag_R, self.tag_t, self.cam_R, self.cam_t)
        return out

    def normal_equations(
        self, r: FloatArray, weight: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
        """The weighted normal equations' blocks: tags (U, dense), cameras (V, 6x6 each),
        tag-camera (W, per observation), and the gradients of each."""
        J_tag, J_cam = self.jacobians()
        wJ_tag = J_tag * weight[..., None]
        n_t = self.n_tags
        U = np.zeros((n_t, 6, n_t, 6))
        g_tag = np.zeros((n_t, 6))
        V, g_cam = self.camera_system(J_cam, weight, r)
        free = self.obs_tag >= 0
        tags = self.obs_tag[free]
        blocks = np.einsum("nji,njk->nik", wJ_tag[free], J_tag[free])
        for i in range(n_t):
            U[i, :, i, :] = blocks[tags == i].sum(0)
        np.add.at(g_tag, tags, np.einsum("nji,nj->ni", wJ_tag[free], r[free]))
        W = np.einsum("nji,njk->nik", wJ_tag[free], J_cam[free])  # (m, 6, 6) tag x camera
        return U.reshape(6 * n_t, 6 * n_t), V, W, g_tag.ravel(), g_cam

    def reduced(
        self, U: FloatArray, V: FloatArray, W: FloatArray, damping: float
    ) -> tuple[FloatArray, FloatArray]:
        """The tag system with the cameras eliminated: S = U - W V^-1 W^T, and V^-1."""
        n_t = self.n_tags
        V_d = V + damping * np.einsum("nii->ni", V)[..., None] * np.eye(6)
        V_inv = np.linalg.inv(V_d + 1e-12 * np.eye(6))
        free = self.obs_tag >= 0
        tags, cams = self.obs_tag[free], self.obs_cam[free]
        WV = np.einsum("mij,mjk->mik", W, V_inv[cams])  # (m, 6, 6)
        S = U + damping * np.diag(np.diag(U))
        # S -= sum over cameras of (sum_i W_ic) V_c^-1 (sum_j W_jc)^T: pairs sharing a camera.
        order = np.argsort(cams, kind="stable")
        bounds = np.searchsorted(cams[order], np.arange(len(self.images) + 1))
        S4 = S.reshape(n_t, 6, n_t, 6)
        for c in range(len(self.images)):
            members = order[bounds[c] : bounds[c + 1]]
            if members.size == 0:
                continue
            for a in members:
                for b in members:
                    S4[tags[a], :, tags[b], :] -= WV[a] @ W[b].T
        return S4.reshape(6 * n_t, 6 * n_t), V_inv

    def step(
        self, damping: float, r: FloatArray, weight: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """A damped Gauss-Newton step: (tag steps (n_t, 6), camera steps (n_c, 6), S)."""
        U, V, W, g_tag, g_cam = self.normal_equations(r, weight)
        S, V_inv = self.reduced(U, V, W, damping)
        free = self.obs_tag >= 0
        tags, cams = self.obs_tag[free], self.obs_cam[free]
        # rhs = -(g_tag - W V^-1 g_cam)
        Vg = np.einsum("cij,cj->ci", V_inv, g_cam)
        rhs = -g_tag.reshape(self.n_tags, 6).copy()
        np.add.at(rhs, tags, np.einsum("mij,mj->mi", W, Vg[cams]))
        d_tag = (
            np.linalg.solve(S + 1e-12 * np.eye(S.shape[0]), rhs.ravel()).reshape(-1, 6)
            if self.n_tags
            else np.zeros((0, 6))
        )
        # d_cam = -V^-1 (g_cam + W^T d_tag)
        back = g_cam.copy()
        np.add.at(back, cams, np.einsum("mji,mj->mi", W, d_tag[tags]))
        d_cam = -np.einsum("cij,cj->ci", V_inv, back)
        return d_tag, d_cam, S

    def moved(
        self, d_tag: FloatArray, d_cam: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        tag_R = (
            self.tag_R @ Rotation.from_rotvec(d_tag[:, :3]).as_matrix()
            if self.n_tags
            else self.tag_R
        )
        tag_t = self.tag_t + d_tag[:, 3:]
        cam_R = Rotation.from_rotvec(d_cam[:, :3]).as_matrix() @ self.cam_R
        cam_t = self.cam_t + d_cam[:, 3:]
        return tag_R, tag_t, cam_R, cam_t


def _levenberg_marquardt(problem: _Problem) -> tuple[FloatArray, float, FloatArray]:
    """Levenberg-Marquardt from the problem's current poses (which it moves): the whitened
    residuals, the Huber cost and the weights at the end."""
    r = problem.residuals(problem.tag_R, problem.tag_t, problem.cam_R, problem.cam_t)
    cost, weight = _huber(r)
    damping = 1e-4
    for _ in range(MAX_ITERATIONS):
        d_tag, d_cam, _S = problem.step(damping, r, weight)
        moved = problem.moved(d_tag, d_cam)
        r_new = problem.residuals(*moved)
        cost_new, weight_new = _huber(r_new)
        if cost_new <= cost:
            problem.tag_R, problem.tag_t, problem.cam_R, problem.cam_t = moved
            done = cost - cost_new <= 1e-10 * cost
            r, cost, weight = r_new, cost_new, weight_new
            damping = max(damping / 3.0, 1e-9)
            if done:
                break
        else:
            damping *= 10.0
            if damping > 1e6:
                break
    return r, cost, weight


def _right_jacobian(rotvec: FloatArray) -> FloatArray:
    """SO(3)'s right Jacobians of rotation vectors (n, 3): d exp(v + e) = exp(v) exp(J e)."""
    theta = np.linalg.norm(rotvec, axis=1)[:, None, None]
    safe = np.where(theta < 1e-8, 1.0, theta)
    a = np.where(theta < 1e-8, 0.5, (1.0 - np.cos(safe)) / safe**2)
    b = np.where(theta < 1e-8, 1.0 / 6.0, (safe - np.sin(safe)) / safe**3)
    K = _skew(rotvec)
    out: FloatArray = np.eye(3) - a * K + b * (K @ K)
    return out


#: Camera iterations at most per evaluation of ``least_squares``'s residuals (they start
#: where the last evaluation left them), and before its first.
CAMERA_ITERATIONS, FIRST_CAMERA_ITERATIONS = 20, 100


def _least_squares(problem: _Problem) -> tuple[FloatArray, float, FloatArray]:
    """The same bundle adjustment by ``scipy.optimize.least_squares``: trust-region
    reflective with the Huber loss (corner :data:`HUBER_SIGMA`), over the free tags' poses,
    with every camera solved for the tags at each evaluation (variable projection, Golub and
    Pereyra). Its Jacobian is analytic: the tags' columns with the cameras' part projected
    out, each image's rows touching only the tags it sees. It is built sparse and handed over
    dense, for the exact trust-region solver: with LSMR, 200 evaluations on 200 views did not
    converge. It reaches the Levenberg-Marquardt's optimum (the same cost to 7 digits) at
    about 5x its time. Returns as :func:`_levenberg_marquardt` does."""
    base_R, base_t = problem.tag_R.copy(), problem.tag_t.copy()
    free = np.flatnonzero(problem.obs_tag >= 0)
    # Pairs (o, q) of sightings in one image, q of a free tag: o's rows get q's tag's columns.
    pair_o, k = np.nonzero(problem.obs_cam[:, None] == problem.obs_cam[free][None, :])
    pair_q = free[k]
    rows = np.concatenate([pair_o, free])
    cols = np.concatenate([problem.obs_tag[pair_q], problem.obs_tag[free]])
    shape = (8 * len(problem.obs_cam), 6 * problem.n_tags)
    at: list[FloatArray] = []

    def move(x: FloatArray) -> FloatArray:
        if at and np.array_equal(at[0], x):
            return at[1]
        steps = x.reshape(-1, 6)
        problem.tag_R = base_R @ Rotation.from_rotvec(steps[:, :3]).as_matrix()
        problem.tag_t = base_t + steps[:, 3:]
        r = problem.solve_cameras(CAMERA_ITERATIONS)
        at[:] = [x.copy(), r]
        return r

    def residuals(x: FloatArray) -> FloatArray:
        out: FloatArray = move(x).ravel()
        return out

    def jacobian(x: FloatArray) -> FloatArray:
        r = move(x)
        _cost, weight = _huber(r)
        J_tag, J_cam = problem.jacobians()
        J_tag[free, :, :3] = (
            J_tag[free, :, :3] @ _right_jacobian(x.reshape(-1, 6)[:, :3])[problem.obs_tag[free]]
        )
        # d(camera)/d(tag) = -V^-1 J_cam^T W J_tag, per image (the cameras' own optimum).
        V, _g = problem.camera_system(J_cam, weight, r)
        V_inv = np.linalg.inv(V + 1e-12 * np.eye(6))
        wJ_cam = J_cam * weight[..., None]
        moved = np.einsum(
            "nij,njk->nik",
            V_inv[problem.obs_cam[pair_q]],
            np.einsum("nji,njk->nik", wJ_cam[pair_q], J_tag[pair_q]),
        )
        blocks = np.concatenate([-np.einsum("nij,njk->nik", J_cam[pair_o], moved), J_tag[free]])
        r_index = (rows[:, None, None] * 8 + np.arange(8)[None, :, None]).repeat(6, axis=2)
        c_index = (cols[:, None, None] * 6 + np.arange(6)[None, None, :]).repeat(8, axis=1)
        sparse = coo_matrix(
            (blocks.ravel(), (r_index.ravel(), c_index.ravel())), shape=shape
        ).tocsr()  # duplicates summed
        dense: FloatArray = sparse.toarray()
        return dense

    if problem.n_tags:
        problem.solve_cameras(FIRST_CAMERA_ITERATIONS)
        result = least_squares(
            residuals,
            np.zeros(6 * problem.n_tags),
            jac=jacobian,
            method="trf",
            tr_solver="exact",
            loss="huber",
            f_scale=HUBER_SIGMA,
            x_scale="jac",
            ftol=1e-8,
            xtol=1e-10,
            gtol=1e-10,
            max_nfev=MAX_ITERATIONS,
        )
        r = move(result.x)
    else:
        r = problem.solve_cameras(FIRST_CAMERA_ITERATIONS)
    cost, weight = _huber(r)
    return r, cost, weight


def serial_inflation(
    residuals: FloatArray, keys: Sequence[TagKey], images: Sequence[int]
) -> FloatArray:
    """How much each sighting's corner covariance grows because its tag's errors run on
    from image to image.

    Photos of a walk or frames of a video see each tag from nearly the same place in
    neighbouring images, so the corners' errors repeat: n sightings carry the information of
    fewer. For each tag, its sightings' residual vectors in image order are a series; its
    long-run variance against its variance is ``1 + 2 sum_k w_k rho_k``, with ``rho_k`` the
    lag-k autocorrelation (uncentred: an error that persists counts as repeating) and the
    Bartlett weights ``w_k = 1 - k / (L + 1)`` over
    ``L = floor(4 (n / 100) ** (2 / 9))`` lags (Newey and West's estimator with their
    automatic lag count). Independent errors give about 1; a series of images each shown
    twice gives about 1.8.

    Parameters
    ----------
    residuals : ndarray, shape (n, m)
        Each sighting's whitened residuals.
    keys : sequence of (family, id)
        Each sighting's tag.
    images : sequence of int
        Each sighting's image index (the order of the series).

    Returns
    -------
    ndarray, shape (n,)
        Each sighting's factor, its tag's, clipped to 1-25.
    """
    out = np.ones(len(keys))
    rows_of: dict[TagKey, list[int]] = {}
    for i, key in enumerate(keys):
        rows_of.setdefault(key, []).append(i)
    for rows in rows_of.values():
        rows.sort(key=lambda i: images[i])
        series = residuals[rows]
        n = len(rows)
        variance = float((series * series).sum())
        if n < 3 or variance <= 0.0:
            continue
        lags = min(int(4.0 * (n / 100.0) ** (2.0 / 9.0)), n - 1)
        total = 1.0
        for k in range(1, lags + 1):
            rho = float((series[:-k] * series[k:]).sum()) / variance
            total += 2.0 * (1.0 - k / (lags + 1.0)) * rho
        out[rows] = np.clip(total, 1.0, MAX_INFLATION)
    return out


def _adjust(
    tags: Mapping[TagKey, Transform],
    cameras: Mapping[int, Transform],
    sightings: Sequence[_Sighting],
    free: Sequence[TagKey],
    camera: Camera,
    solver: str = "lm",
) -> tuple[
    dict[TagKey, Transform],
    dict[int, Transform],
    dict[TagKey, FloatArray],
    dict[TagKey, float],
    float,
]:
    """The bundle adjustment (Levenberg-Marquardt on the tags with the cameras eliminated,
    Huber-weighted): tag poses (the ``free`` ones), camera poses, the tags' covariances."""
    problem = _Problem(tags, cameras, sightings, free, camera)
    solve = _least_squares if solver == "least_squares" else _levenberg_marquardt
    r, cost, weight = solve(problem)
    n_obs = len(sightings)
    dof = max(8 * n_obs - 6 * (problem.n_tags + len(problem.images)), 1)
    chi2_dof = cost / dof
    # Variance components: each tag's corners get the scale its own residuals show (the
    # corner covariances are right on average only), then the solve runs again.
    redundancy = dof / (8.0 * n_obs)
    tag_of = np.array([hash(s.key) for s in sightings])
    for _ in range(VARIANCE_ROUNDS):
        per_obs = _huber_terms(r).sum(1)
        factor = np.ones(n_obs)
        for key in set(tag_of.tolist()):
            mine = tag_of == key
            f = per_obs[mine].sum() / (8.0 * mine.sum() * redundancy)
            factor[mine] = np.clip(f, 1.0 / 4.0, 25.0)
        problem.whiten = problem.whiten / np.sqrt(factor)[:, None, None]
        r, cost, weight = solve(problem)
    # Neighbouring images share their corner errors: each tag's sightings count as fewer.
    inflation = serial_inflation(r, [s.key for s in sightings], [s.image for s in sightings])
    _d_tag, _d_cam, S = problem.step(0.0, r, weight / inflation[:, None])
    covariance: dict[TagKey, FloatArray] = {}
    if problem.n_tags:
        # After the variance components the fit's chi-square per degree of freedom is about
        # 1; sigmas are never reported below what the corner covariances alone give.
        inverse = np.linalg.pinv(S) * max(cost / dof, 1.0)
        for i, key in enumerate(problem.free):
            block = inverse[6 * i : 6 * i + 6, 6 * i : 6 * i + 6]
            rotate = np.eye(6)
            rotate[:3, :3] = problem.tag_R[i]  # the rotation step is in the tag's own frame
            covariance[key] = rotate @ block @ rotate.T
    solved = dict(tags)
    for i, key in enumerate(problem.free):
        solved[key] = Transform(problem.tag_R[i], problem.tag_t[i])
    solved_cameras = {
        image: Transform(problem.cam_R[i], problem.cam_t[i])
        for i, image in enumerate(problem.images)
    }
    error = np.linalg.solve(problem.whiten, r[:, :, None])[:, :, 0].reshape(n_obs, 4, 2)
    residual: dict[TagKey, float] = {}
    keys = [s.key for s in sightings]
    for key in solved:
        mine = [i for i, k in enumerate(keys) if k == key]
        if mine:
            residual[key] = float(np.sqrt((error[mine] ** 2).sum(-1).mean()))
    return solved, solved_cameras, covariance, residual, chi2_dof
