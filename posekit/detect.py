"""The public ``detect()``: find markers, refine their corners, estimate their poses."""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt

from posekit.backends.apriltag import AprilTagBackend
from posekit.backends.aruco import ArucoBackend
from posekit.camera import Camera, check_hfov
from posekit.detection import Backend, Detection
from posekit.errors import InvalidInputError
from posekit.families import Family, get_family, printed_cells
from posekit.image import GrayImage, to_gray
from posekit.jpeg import Quantisation
from posekit.misread import finer_markers, unprinted
from posekit.pose import estimate_pose
from posekit.refine import MAX_SHARPENING, refine_quads_many, straighten_corners
from posekit.template import TEMPLATE_MAX_CELL_PX, fit_templates, quad_cell_px
from posekit.validation import check_positive

__all__ = ["BACKENDS", "REFINE_MODES", "Detector", "Found", "TagSizes", "detect"]

#: Backend name -> factory(families, **options). A table, not an if-chain.
BACKENDS: dict[str, Callable[..., Backend]] = {
    "apriltag": AprilTagBackend,
    "aruco": ArucoBackend,
}

#: How ``Detector`` refines corners (its ``refine``).
REFINE_MODES = ("edges", "template", "none")

#: Tag sizes by id, or by (family, id); see ``Detector``.
TagSizes = Mapping[Any, float]


class Found(NamedTuple):
    """One image after :meth:`Detector.find_markers`: what :meth:`Detector.refine_and_pose`
    needs to finish it."""

    gray: GrayImage
    detections: list[Detection]
    #: The camera for this image's size (None without a camera or a field of view).
    camera: Camera | None


def _straightened(detections: list[Detection], camera: Camera) -> list[Detection]:
    """The tags the edge fit left alone, their corners moved off the straight lines the
    AprilTag library fits to sides a distorted lens curves (:func:`straighten_corners`)."""
    declined = [i for i, d in enumerate(detections) if not d.refined]
    if not declined:
        return detections
    moved = straighten_corners(np.array([detections[i].corners for i in declined]), camera)
    out = list(detections)
    for i, corners in zip(declined, moved, strict=True):
        out[i] = detections[i].with_corners(corners, refined=False)
    return out


def _sharpening(value: float | str) -> float | None:
    """``Detector``'s ``sharpening``: None for "auto", else the amount, checked."""
    if isinstance(value, str) and value.strip().lower() == "auto":
        return None
    try:
        amount = math.nan if isinstance(value, (bool, np.bool_)) else float(value)
    except (TypeError, ValueError):
        amount = math.nan
    if not 0.0 <= amount <= MAX_SHARPENING:
        raise InvalidInputError(
            f"Expected sharpening to be 'auto' or an amount from 0 to {MAX_SHARPENING:g}, got "
            f"{value!r}."
        )
    return amount


class Detector:
    """A reusable marker detector: backend, corner refinement and pose in one object.

    Creating the backend costs milliseconds (AprilTag builds its decoding tables), so make one
    ``Detector`` and call :meth:`detect` per image. One detector may be used from several
    threads at once; calls into the C libraries are serialised per detector.

    Parameters
    ----------
    families : sequence of str or Family
        Family names (``docs/conventions.md``), or :class:`Family` objects such as a custom
        dictionary's (``Family.from_dictionary_file``); several are searched in one call.
    backend : {"apriltag", "aruco"}
    camera : Camera, optional
        With ``tag_size`` (or ``tag_sizes``), each detection gets a ``pose``. Images must have
        the camera's calibrated size when it has one.
    hfov_deg : float, optional
        Instead of ``camera``: an approximate camera per image from its size and this
        horizontal field of view (:meth:`Camera.from_fov`), so images of any size are posed.
    tag_size : float, optional
        Side of the detection square in metres, for ids without an entry in ``tag_sizes``.
    tag_sizes : mapping, optional
        Size per id (``{3: 0.08}``) or per ``(family, id)``.
    refine : bool or {"edges", "template", "none"}
        ``"edges"`` (or True, the default): fit the four sides of each tag for sub-pixel
        corners (``posekit.refine``). A tag whose fit fails keeps the backend's corners
        (``Detection.refined`` is False); with a distorted lens, the apriltag backend's are
        straightened first (``straighten_corners``). ``"template"``: then also fit each small
        tag's whole printed image to its pixels (``posekit.template``; cells under
        ``TEMPLATE_MAX_CELL_PX``), for corners about half as far off on small tags, at a few
        milliseconds a tag. ``"none"`` (or False): the backend's corners.
    refuse_misread : bool
        Drop a detection of a weak family (25 bits or fewer) whose quad is better explained by
        a marker of a finer family: a tag36h11 tag "decoded" as DICT_4X4_1000, say
        (:func:`posekit.misread.finer_markers`), or whose white paper is not flat, as a
        printed symbol's strokes are not (:func:`posekit.misread.unprinted`; default True).
    sharpening : "auto" or float
        With the edge fit: how much the camera sharpened its images, as the amount ``a`` of
        an unsharp mask of 1 px (``image + a (image - blurred)``, which puts a halo on both
        sides of a step). ``"auto"`` (the default) finds it in each image from a few of its
        tags and fits the image's sides again with it where there is any
        (``posekit.refine``, "Sharpening"); 0 fits no halos and looks for none (faster); an
        amount fits every image with it.
    template_max_cell_px : float
        With ``refine="template"``: the tags fitted whole are those whose cells are under this
        (px, along the shortest side; default ``TEMPLATE_MAX_CELL_PX``, 6). ``inf`` fits every
        tag whole: on the ``jpeg`` renders the corners go from 0.023 to 0.007 px, at about
        ten times the time (large tags have tens of thousands of pixels).
    **options
        Backend tuning with the libraries' defaults: apriltag ``decimate=2.0, blur=0.0,
        refine_edges=True, threads=1``, and per family ``max_hamming`` and ``min_margin``
        (``AprilTagBackend``); aruco ``corner_refinement="subpix",
        parameters={...}`` (``cv2.aruco.DetectorParameters`` attributes).
    """

    def __init__(
        self,
        families: Sequence[str | Family] = ("tag36h11",),
        *,
        backend: str = "apriltag",
        camera: Camera | None = None,
        hfov_deg: float | None = None,
        tag_size: float | None = None,
        tag_sizes: TagSizes | None = None,
        refine: bool | str = True,
        refuse_misread: bool = True,
        template_max_cell_px: float = TEMPLATE_MAX_CELL_PX,
        sharpening: float | str = "auto",
        **options: Any,
    ) -> None:
        if isinstance(families, (str, Family)):
            families = (families,)
        if not families:
            raise InvalidInputError("Expected at least one family, got none.")
        if backend not in BACKENDS:
            raise InvalidInputError(
                f"Expected backend to be one of {', '.join(BACKENDS)}, got {backend!r}."
            )
        _check_camera(camera)
        if camera is not None and hfov_deg is not None:
            raise InvalidInputError("Expected a camera or a field of view, got both.")
        self.hfov_deg = None if hfov_deg is None else check_hfov(hfov_deg)
        self._fov_cameras: dict[tuple[int, int], Camera] = {}
        resolved = {family.name: family for family in map(get_family, families)}
        self.families = tuple(resolved)
        self._families = resolved
        self.backend_name = backend
        self.camera = camera
        self.tag_size = None if tag_size is None else check_positive(tag_size, "tag_size")
        self.tag_sizes: dict[Any, float] = {}
        for key, value in (tag_sizes or {}).items():
            self.tag_sizes[key] = check_positive(value, f"tag_sizes[{key!r}]")
        if isinstance(refine, (bool, np.bool_)):
            refine = "edges" if refine else "none"
        if refine not in REFINE_MODES:
            raise InvalidInputError(
                f"Expected refine to be one of {', '.join(REFINE_MODES)} (or True / False), "
                f"got {refine!r}."
            )
        #: How corners are refined: "edges", "template" or "none" (``refine``).
        self.refine_mode = str(refine)
        try:
            limit = float(template_max_cell_px)
        except (TypeError, ValueError):
            limit = math.nan
        if not limit > 0:  # nan too; inf fits every tag whole
            raise InvalidInputError(
                f"Expected template_max_cell_px to be a number > 0 (inf for every tag), got "
                f"{template_max_cell_px!r}."
            )
        self.template_max_cell_px = limit
        #: The camera's unsharp mask amount, or None to find it per image (``sharpening``).
        self.sharpening = _sharpening(sharpening)
        self.refine = self.refine_mode != "none"
        self.refuse_misread = bool(refuse_misread)
        try:
            self._backend = BACKENDS[backend](tuple(resolved.values()), **options)
        except TypeError as exc:
            raise InvalidInputError(f"Unknown option for the {backend} backend: {exc}") from exc

    def camera_for(self, width: int, height: int) -> Camera | None:
        """The camera for an image of this size: the given one, or one from ``hfov_deg``.

        Parameters
        ----------
        width, height : int
            The image's size in pixels.

        Returns
        -------
        Camera or None
            None without a camera or a field of view.
        """
        if self.hfov_deg is None:
            return self.camera
        camera = self._fov_cameras.get((width, height))
        if camera is None:
            camera = Camera.from_fov(width, height, self.hfov_deg)
            self._fov_cameras[(width, height)] = camera
        return camera

    def size_for(self, family: str, marker_id: int) -> float | None:
        """The tag size for one marker, or None when none was given.

        Parameters
        ----------
        family : str
        marker_id : int

        Returns
        -------
        float or None
            ``tag_sizes[(family, id)]``, else ``tag_sizes[id]``, else ``tag_size``.
        """
        for key in ((family, marker_id), marker_id):
            if key in self.tag_sizes:
                return self.tag_sizes[key]
        return self.tag_size

    def detect(self, image: Any) -> list[Detection]:
        """Detect markers in one image (a path or an array: gray, BGR or BGRA, uint8/uint16).

        Returns detections sorted by family and id, with refined corners and, when a camera
        and a size are known, a pose.

        Parameters
        ----------
        image : str, Path or ndarray
            A file, or an image array (H, W), (H, W, 3) BGR or (H, W, 4) BGRA.

        Returns
        -------
        list of Detection

        Raises
        ------
        ImageError
            If the file is missing, unreadable or not an image.
        InvalidInputError
            If the image does not have the camera's calibrated size.
        """
        return self.refine_and_pose([self.find_markers(image)])[0]

    def detect_many(self, images: Sequence[Any]) -> list[list[Detection]]:
        """:meth:`detect` for several images: the same detections, faster, since the sides of
        all their tags are fitted in one batch (``posekit.refine.refine_quads_many``).

        A bad image raises for the call; ``posekit detect`` keeps the others (it uses
        :meth:`find_markers` per image, then :meth:`refine_and_pose`).

        Parameters
        ----------
        images : sequence of str, Path or ndarray

        Returns
        -------
        list of list of Detection
            One list per image, in order.
        """
        return self.refine_and_pose([self.find_markers(image) for image in images])

    def find_markers(self, image: Any) -> Found:
        """The first half of :meth:`detect`: the image in gray, checked against the camera,
        and the backend's detections (not refined, no pose).

        Parameters
        ----------
        image : str, Path or ndarray

        Returns
        -------
        Found
        """
        gray = to_gray(image)
        camera = self.camera_for(gray.shape[1], gray.shape[0])
        if camera is not None:
            camera.check_image_size(gray.shape[1], gray.shape[0])
        detections = self._backend.detect(gray)
        if self.refuse_misread:
            # What a misread detection may truly be: the predefined dictionaries and ours.
            also = tuple(self._families.values())
            finer = finer_markers(gray, detections, self._families, also)
            detections = [d for d, truth in zip(detections, finer, strict=True) if truth is None]
            symbol = unprinted(gray, detections, self._families)
            detections = [d for d, refused in zip(detections, symbol, strict=True) if not refused]
        return Found(gray, detections, camera)

    def refine_and_pose(self, found: Sequence[Found]) -> list[list[Detection]]:
        """The second half of :meth:`detect`, for images from :meth:`find_markers`: corners
        refined (all images' tags in one fit), poses, and the order.

        Parameters
        ----------
        found : sequence of Found
            From :meth:`find_markers`, of images of one camera.

        Returns
        -------
        list of list of Detection
            One list per image, as :meth:`detect` returns it.
        """
        batch = [list(f.detections) for f in found]
        if self.refine and any(batch):
            quantisation = [
                Quantisation.from_image(f.gray) if ds else None
                for f, ds in zip(found, batch, strict=True)
            ]
            batch, sharpening = self._refined(batch, found, quantisation)
            if isinstance(self._backend, AprilTagBackend):
                batch = self._declined_again(batch, found)
            camera = self.camera
            if self.backend_name == "apriltag" and camera is not None and camera.has_distortion:
                batch = [_straightened(ds, camera) for ds in batch]
            if self.refine_mode == "template":
                batch = [
                    self._template_fitted(ds, f.gray, a)
                    for ds, f, a in zip(batch, found, sharpening, strict=True)
                ]
        return [self._posed(ds, f.camera) for ds, f in zip(batch, found, strict=True)]

    def _refined(
        self,
        batch: list[list[Detection]],
        found: Sequence[Found],
        quantisation: Sequence[Quantisation | None],
    ) -> tuple[list[list[Detection]], list[float]]:
        """The edge fit of all images' tags in one batch: each tag with the fit's corners
        where it took them, else as it was; and each image's sharpening: the given amount,
        or as the fit found it (``EdgeFit.sharpening``; 0 for an image with no tag fitted)."""
        # One lens for the fit: only a given camera has distortion (fov cameras have none).
        fits = refine_quads_many(
            [f.gray for f in found],
            [np.array([d.corners for d in ds]).reshape(-1, 4, 2) for ds in batch],
            [[self._families[d.family].width_at_border for d in ds] for ds in batch],
            self.camera,
            cells=[[self._printed(d.family, d.id) for d in ds] for ds in batch],
            quantisation=quantisation,
            sharpening=self.sharpening,
        )
        refined = [
            [
                d.with_corners(fit.corners, refined=True, covariance=fit.covariance)
                if fit.ok
                else d
                for d, fit in zip(ds, image_fits, strict=True)
            ]
            for ds, image_fits in zip(batch, fits, strict=True)
        ]
        if self.sharpening is not None:
            return refined, [self.sharpening] * len(fits)
        return refined, [
            max((f.sharpening for f in image_fits), default=0.0) for image_fits in fits
        ]

    def _declined_again(
        self, batch: list[list[Detection]], found: Sequence[Found]
    ) -> list[list[Detection]]:
        """The tags the edge fit declined, with their corners from the library at decimation
        1 in a crop around their quads (``AprilTagBackend.detect_at_full_resolution``): the
        decimated image's quad of a small tag can be a pixel or more off, and those are the
        corners a declined tag keeps. On the declined tags of 100 renders a preset (seed 1),
        the largest corner error's median went 0.29 -> 0.13 px on ``photo``, 0.42 -> 0.34
        on ``small`` and 0.29 -> 0.28 on ``far``, and rotation errors over 10 degrees 18 ->
        11, 15 -> 12 and 14 -> 8 (docs/conventions.md, "Declined tags")."""
        assert isinstance(self._backend, AprilTagBackend)
        out = []
        for ds, f in zip(batch, found, strict=True):
            kept = []
            for d in ds:
                again = None if d.refined else self._backend.detect_at_full_resolution(f.gray, d)
                kept.append(d if again is None else d.with_corners(again.corners, refined=False))
            out.append(kept)
        return out

    def _template_fitted(
        self, detections: list[Detection], gray: GrayImage, sharpening: float = 0.0
    ) -> list[Detection]:
        """Small tags' corners from their whole printed image (``posekit.template``), with
        the halos of the image's ``sharpening``, where that fit passes its checks; the
        others as they are."""
        out = list(detections)
        picked: list[int] = []
        printed: list[npt.NDArray[np.bool_]] = []
        widths: list[int] = []
        for i, det in enumerate(detections):
            width = self._families[det.family].width_at_border
            cells = self._printed(det.family, det.id)
            small = quad_cell_px(det.corners, width) < self.template_max_cell_px
            if cells is not None and small:
                picked.append(i)
                printed.append(cells)
                widths.append(width)
        if not picked:
            return out
        fits = fit_templates(
            gray,
            [detections[i].corners for i in picked],
            printed,
            widths,
            self.camera,
            sharpening,
        )
        for i, fit in zip(picked, fits, strict=True):
            if fit.ok:
                out[i] = detections[i].with_corners(
                    fit.corners, refined=True, covariance=fit.covariance
                )
        return out

    def _printed(self, family: str, marker_id: int) -> npt.NDArray[np.bool_] | None:
        """The decoded tag's printed cells, which the edge fit models (``printed_cells``)."""
        return printed_cells(self._families[family], marker_id)

    def _posed(self, detections: list[Detection], camera: Camera | None) -> list[Detection]:
        out: list[Detection] = []
        for det in detections:
            size = self.size_for(det.family, det.id)
            if camera is not None and size is not None:
                det = det.with_pose(estimate_pose(det, camera, size))
            out.append(det)
        out.sort(key=lambda d: (d.family, d.id, float(d.center[1]), float(d.center[0])))
        return out

    def __repr__(self) -> str:
        return (
            f"Detector(families={list(self.families)}, backend={self.backend_name!r}, "
            f"refine={self.refine_mode!r}, camera={self.camera!r})"
        )


def _check_camera(camera: Any) -> None:
    if camera is not None and not isinstance(camera, Camera):
        raise InvalidInputError(
            f"Expected camera to be a posekit.Camera, got {type(camera).__name__}."
        )


_CACHE: dict[tuple[Any, ...], Detector] = {}
_CACHE_LOCK = threading.Lock()


def detect(
    image: Any,
    *,
    families: Sequence[str | Family] = ("tag36h11",),
    backend: str = "apriltag",
    camera: Camera | None = None,
    tag_size: float | None = None,
    tag_sizes: TagSizes | None = None,
    refine: bool | str = True,
    **options: Any,
) -> list[Detection]:
    """Detect markers in an image; see :class:`Detector` for the parameters.

    Detectors are cached by their parameters, so calling this in a loop does not rebuild the
    backend each time.

    Parameters
    ----------
    image : str, Path or ndarray
        A file or an image array, as for :meth:`Detector.detect`.
    families, backend, camera, tag_size, tag_sizes, refine, **options
        As for :class:`Detector`.

    Returns
    -------
    list of Detection
        Sorted by family and id.

    Examples
    --------
    >>> import numpy as np, posekit
    >>> posekit.detect(np.zeros((48, 64), np.uint8))
    []
    """
    if isinstance(families, (str, Family)):
        families = (families,)
    _check_camera(camera)  # before the key: a wrong type must not share a camera-less entry
    try:
        key = (
            tuple(families),
            backend,
            None if camera is None else camera.key(),
            repr(tag_size),
            repr(sorted((tag_sizes or {}).items(), key=repr)),
            refine,
            repr(sorted(options.items())),
        )
    except (TypeError, AttributeError) as exc:
        raise InvalidInputError(f"Expected detect()'s arguments as documented: {exc}.") from exc
    with _CACHE_LOCK:
        detector = _CACHE.get(key)
        if detector is None:
            detector = Detector(
                families,
                backend=backend,
                camera=camera,
                tag_size=tag_size,
                tag_sizes=tag_sizes,
                refine=refine,
                **options,
            )
            if len(_CACHE) > 32:
                _CACHE.clear()
            _CACHE[key] = detector
    return detector.detect(image)
