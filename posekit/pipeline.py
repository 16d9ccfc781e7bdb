"""One image or video frame -> detections -> records: what every engine runs.

:class:`DetectorConfig` is the picklable description a worker builds its :class:`Pipeline`
from; :meth:`Pipeline.process` takes a few consecutive units, reads and searches each on its
own (a bad one fails alone), refines all their tags in one fit, then records each image.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from posekit.camera import Camera
from posekit.detect import Detector, Found
from posekit.detection import Detection
from posekit.draw import annotate
from posekit.errors import InvalidInputError, PosekitError
from posekit.families import Family
from posekit.image import decode_image, load_image
from posekit.inputs import Unit
from posekit.layout import Body, Layout
from posekit.locate import (
    CameraLocation,
    body_orientation,
    locate_camera,
    resolve_with_layout,
)
from posekit.orientation import Orientation
from posekit.records import body_record, camera_record, detection_record
from posekit.template import TEMPLATE_MAX_CELL_PX

__all__ = ["DetectorConfig", "Pipeline", "UnitResult", "world_axis_length", "write_annotated"]

#: ``DetectorConfig.keep_images``: none, video (and live) frames, or every image.
KEEP_IMAGES = ("none", "video", "all")
#: What a bad input raises: posekit's own errors, the OS's and OpenCV's.
INPUT_ERRORS = (PosekitError, OSError, cv2.error)


@dataclass(frozen=True)
class DetectorConfig:
    """Everything a worker needs to build its :class:`~posekit.Detector` (picklable).

    ``camera`` and ``hfov_deg`` are alternatives; with neither, records carry corners and no
    pose. With a ``layout`` and a camera, each image also gets a camera record
    (``locate_camera``) and a record per seen layout body.
    """

    families: tuple[str | Family, ...] = ("tag36h11",)
    backend: str = "apriltag"
    camera: Camera | None = None
    hfov_deg: float | None = None
    tag_size: float | None = None
    tag_sizes: Mapping[Any, float] | None = None
    refine: bool | str = True
    #: With ``refine="template"``, the largest cells (px) of the tags fitted whole.
    template_max_cell_px: float = TEMPLATE_MAX_CELL_PX
    options: Mapping[str, Any] = field(default_factory=dict)
    layout: Layout | None = None
    #: Results also carry the :class:`~posekit.Detection` objects (``UnitResult.detections``),
    #: for callers that go on computing with them (``posekit map``).
    keep_detections: bool = False
    #: Which results carry their image's pixels (``UnitResult.image``) for the caller to draw
    #: (``"none"``, ``"video"``: video and live frames, ``"all"``); a worker does not annotate
    #: an image whose pixels it returns. ``posekit track`` draws after tracking, and annotated
    #: videos are written by the caller, in frame order.
    keep_images: str = "none"

    def __post_init__(self) -> None:
        if self.keep_images not in KEEP_IMAGES:
            raise InvalidInputError(
                f"Expected keep_images in {', '.join(KEEP_IMAGES)}, got {self.keep_images!r}."
            )

    def build(self) -> Detector:
        """The detector; raises a :class:`PosekitError` for a bad configuration."""
        return Detector(
            self.families,
            backend=self.backend,
            camera=self.camera,
            hfov_deg=self.hfov_deg,
            tag_size=self.tag_size,
            tag_sizes=self.tag_sizes,
            refine=self.refine,
            template_max_cell_px=self.template_max_cell_px,
            **dict(self.options),
        )


@dataclass(frozen=True)
class UnitResult:
    """What one image gave: its records, or the reason it failed; and its annotated image
    (output name, encoded file) where the worker returns it rather than writing it."""

    source: str
    frame: int | None
    records: tuple[dict[str, Any], ...] = ()
    error: str | None = None
    annotated: tuple[str, bytes] | None = None
    detections: tuple[Detection, ...] | None = None
    time_s: float | None = None
    image: npt.NDArray[np.uint8] | None = None
    #: The unit's output name (``Unit.name``): where its annotated image goes.
    name: str | None = None
    #: The camera the image was posed with (kept with the detections).
    camera: Camera | None = None

    @classmethod
    def failed(cls, unit: Unit, message: str) -> UnitResult:
        """A failure whose message is led by the input it concerns."""
        text = message if message.startswith(unit.source) else f"{unit.where()}: {message}"
        return cls(unit.source, unit.frame, error=text, time_s=unit.time_s)


class Pipeline:
    """A worker's detector, layout and annotation folder, and what it does with each image.

    With ``return_annotated``, annotated images come back in each result (encoded as their
    output name's suffix says) for the caller to write under ``annotate_dir``, for workers
    that cannot see that folder.
    """

    def __init__(
        self,
        config: DetectorConfig,
        annotate_dir: str | Path | None = None,
        detector: Detector | None = None,
        *,
        return_annotated: bool = False,
    ) -> None:
        self.detector = detector if detector is not None else config.build()
        self.layout = config.layout
        self.keep_detections = config.keep_detections
        self.keep_images = config.keep_images
        self.annotate_dir = None if annotate_dir is None else Path(annotate_dir)
        self.return_annotated = return_annotated

    def process(self, units: Sequence[Unit]) -> list[UnitResult]:
        """Several consecutive images, one result each in order; a bad one fails alone."""
        results: list[UnitResult | None] = [None] * len(units)
        found: list[tuple[int, npt.NDArray[Any], Found]] = []
        for i, unit in enumerate(units):
            try:
                if unit.error is not None:
                    raise PosekitError(unit.error)
                image = _pixels(unit)
                found.append((i, image, self.detector.find_markers(image)))
            except INPUT_ERRORS as exc:
                results[i] = UnitResult.failed(unit, str(exc))
        try:
            finished: list[list[Detection]] | None = self.detector.refine_and_pose(
                [f for _i, _image, f in found]
            )
        except INPUT_ERRORS:
            finished = None  # one of them is at fault: finish them one by one
        for k, (i, image, f) in enumerate(found):
            try:
                detections = (
                    finished[k] if finished is not None else self.detector.refine_and_pose([f])[0]
                )
                results[i] = self._record(units[i], image, detections, f.camera)
            except INPUT_ERRORS as exc:
                results[i] = UnitResult.failed(units[i], str(exc))
        return [r for r in results if r is not None]

    def _record(
        self,
        unit: Unit,
        image: npt.NDArray[Any],
        detections: list[Detection],
        camera: Camera | None,
    ) -> UnitResult:
        """One image's records (and its annotated copy, when annotating)."""
        located = self._locate(detections, camera)
        if located is not None and self.layout is not None:
            detections, located = resolve_with_layout(detections, located, self.layout)
        records = tuple(
            detection_record(unit.source, unit.frame, d, unit.time_s) for d in detections
        )
        if located is not None:
            wpilib = self.layout is not None and self.layout.world == "wpilib"
            records += (
                camera_record(unit.source, unit.frame, located, wpilib=wpilib, time_s=unit.time_s),
            )
        records += tuple(
            body_record(unit.source, unit.frame, body, orientation, unit.time_s)
            for body, orientation in self._bodies(detections, camera)
        )
        annotated = None
        keep = self.keep_images == "all" or (self.keep_images == "video" and unit.frame is not None)
        if self.annotate_dir is not None and not keep:
            target = self.annotate_dir / unit.name
            drawn = annotate(
                image if image.dtype == np.uint8 else _to8(image),
                detections,
                camera,
                world2cam=None if located is None else located.world2cam,
                world_axis_length=world_axis_length(self.layout),
            )
            if self.return_annotated:
                ok, encoded = cv2.imencode(target.suffix, drawn)
                if not ok:
                    raise PosekitError(f"{target}: could not encode the annotated image.")
                annotated = (unit.name, encoded.tobytes())
            else:
                write_annotated(target, drawn)
        kept = tuple(detections) if self.keep_detections else None
        pixels = (image if image.dtype == np.uint8 else _to8(image)) if keep else None
        return UnitResult(
            unit.source,
            unit.frame,
            records,
            annotated=annotated,
            detections=kept,
            time_s=unit.time_s,
            image=pixels,
            name=unit.name,
            camera=camera if self.keep_detections else None,
        )

    def _locate(self, detections: list[Detection], camera: Camera | None) -> CameraLocation | None:
        """The camera in the layout's world, when a layout is given and one of its tags is seen."""
        if self.layout is None or camera is None:
            return None
        if not any((d.family, d.id) in self.layout for d in detections):
            return None
        return locate_camera(detections, camera, self.layout)

    def _bodies(
        self, detections: list[Detection], camera: Camera | None
    ) -> list[tuple[Body, Orientation]]:
        """Each layout body whose three tags were all seen once, with a pose, and its
        orientation."""
        if self.layout is None or camera is None or not self.layout.bodies:
            return []
        posed = [d for d in detections if d.pose is not None]
        out = []
        for body in self.layout.bodies.values():
            ids = (body.origin, body.nose, body.side)
            mine = [d for d in posed if d.id in ids]
            if sorted(d.id for d in mine) != sorted(ids):
                continue  # a tag unseen, or an id seen twice (two families): no record
            out.append((body, body_orientation(mine, body=body, camera=camera)))
        return out


def write_annotated(target: Path, image: npt.NDArray[Any] | bytes) -> None:
    """Write an annotated image (pixels, or a file's encoded bytes), making its folder."""
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(image, bytes):
            target.write_bytes(image)
            return
        written = cv2.imwrite(str(target), image)
    except OSError as exc:
        raise PosekitError(f"{target}: could not write the annotated image: {exc}.") from exc
    if not written:
        raise PosekitError(f"{target}: could not write the annotated image.")


def _pixels(unit: Unit) -> npt.NDArray[Any]:
    """A unit's image: a video frame's pixels, shipped bytes decoded, or the file read."""
    if unit.image is not None:
        return unit.image
    if unit.data is not None:
        return decode_image(unit.data, unit.source)
    return load_image(unit.source)


def world_axis_length(layout: Layout | None) -> float:
    """How long a layout's world axes are drawn: 1.5 times its largest tag (0 without one)."""
    return 0.0 if layout is None else 1.5 * max((tag.size for tag in layout), default=0.0)


def _to8(image: npt.NDArray[Any]) -> npt.NDArray[np.uint8]:
    return np.asarray(cv2.convertScaleAbs(image, alpha=255.0 / 65535.0), dtype=np.uint8)
