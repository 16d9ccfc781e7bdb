"""Annotation of images: outlines, ids, corner 0, frame axes and a short pose label."""

from __future__ import annotations

import cv2
import numpy as np
import numpy.typing as npt

from posekit.camera import Camera
from posekit.detection import Detection
from posekit.transform import Transform

__all__ = ["AXIS_COLORS_BGR", "annotate", "axis_endpoints", "draw_axes", "place_labels"]

#: x red, y green, z blue (OpenCV's drawFrameAxes colours), in BGR.
AXIS_COLORS_BGR = ((0, 0, 255), (0, 255, 0), (255, 0, 0))
_OUTLINE = (0, 255, 255)
#: The outline of a tag whose pose is ambiguous and not resolved (orange): a person should doubt it.
_OUTLINE_DOUBT = (0, 140, 255)
_CORNER0 = (255, 0, 255)
#: How strongly an ambiguous pose's alternative axes are drawn over the image.
_ALTERNATIVE_WEIGHT = 0.4


def _scale(image: npt.NDArray[np.uint8]) -> tuple[int, float]:
    """Line thickness and font scale that stay readable at any image size."""
    side = min(image.shape[:2])
    return max(1, round(side / 400)), max(0.35, side / 1100)


def axis_endpoints(tag2cam: Transform, camera: Camera, length: float) -> npt.NDArray[np.float64]:
    """Pixels of the frame origin and the ends of its x, y, z axes, shape (4, 2)."""
    points = np.array([[0.0, 0, 0], [length, 0, 0], [0, length, 0], [0, 0, length]])
    return camera.project(tag2cam.apply(points))


def draw_axes(
    image: npt.NDArray[np.uint8],
    tag2cam: Transform,
    camera: Camera,
    length: float,
    thickness: int,
) -> None:
    """Draw a frame's axes in place: ``cv2.drawFrameAxes`` for pinhole cameras, the same
    drawing through the fisheye projection otherwise."""
    if camera.model == "pinhole":
        cv2.drawFrameAxes(image, camera.K, camera.dist, tag2cam.rvec, tag2cam.t, length, thickness)
        return
    ends = axis_endpoints(tag2cam, camera, length)
    origin = tuple(round(v) for v in ends[0])
    for end, color in zip(ends[1:], AXIS_COLORS_BGR, strict=True):
        cv2.line(image, origin, tuple(round(v) for v in end), color, thickness, cv2.LINE_AA)


def annotate(
    image: npt.NDArray[np.uint8],
    detections: list[Detection],
    camera: Camera | None = None,
    *,
    world2cam: Transform | None = None,
    world_axis_length: float = 0.0,
) -> npt.NDArray[np.uint8]:
    """A BGR copy of ``image`` with every detection drawn.

    Tag outlines, a dot on corner 0 (the printed top-left), the id, and where a pose is known
    the tag's axes (length tag size / 2, lines thick in proportion to the image) and a label
    with the distance and theta/phi/psi in degrees. Labels never cover each other or a tag,
    nor leave the image:
    each is placed above, below, right or left of its tag, shortened, or dropped
    (:func:`place_labels`).
    A pose that is ambiguous and was not resolved by other evidence (``TagPose.ambiguous``,
    ``resolved_by == "single"``) is drawn in doubt: an orange outline, a ``?`` after its label
    and its alternative's axes faint beside its own. With ``world2cam`` (a layout's camera
    pose), the world frame's axes too, drawn thicker.

    Parameters
    ----------
    image : ndarray
        Gray, BGR or BGRA, uint8.
    detections : list of Detection
    camera : Camera, optional
        Needed to draw axes.
    world2cam : Transform, optional
    world_axis_length : float
        Length of the world axes, metres.

    Returns
    -------
    ndarray
        A BGR copy with the drawing.
    """
    if image.ndim == 2:
        canvas = np.asarray(cv2.cvtColor(image, cv2.COLOR_GRAY2BGR), dtype=np.uint8)
    elif image.shape[2] == 4:
        canvas = np.asarray(cv2.cvtColor(image, cv2.COLOR_BGRA2BGR), dtype=np.uint8)
    else:
        canvas = image.copy()
    thickness, font = _scale(canvas)
    if world2cam is not None and camera is not None and world_axis_length > 0:
        draw_axes(canvas, world2cam, camera, world_axis_length, 2 * thickness)
    doubtful: list[Detection] = []
    labels: list[tuple[list[str], npt.NDArray[np.float64]]] = []
    for det in detections:
        pose = det.pose
        doubt = pose is not None and pose.ambiguous and pose.resolved_by == "single"
        quad = np.round(det.corners * 16).astype(np.int32).reshape(-1, 1, 2)
        outline = _OUTLINE_DOUBT if doubt else _OUTLINE
        cv2.polylines(canvas, [quad], True, outline, thickness, cv2.LINE_AA, shift=4)
        c0 = tuple(round(v) for v in det.corners[0])
        cv2.circle(canvas, c0, 2 * thickness + 1, _CORNER0, -1, cv2.LINE_AA)
        if det.pose is not None and camera is not None:
            draw_axes(canvas, det.pose.tag2cam, camera, det.pose.tag_size / 2.0, thickness)
            if doubt:
                doubtful.append(det)
        labels.append((_label_texts(det, camera is not None), det.corners))
    if doubtful and camera is not None:
        # Drawn on a copy and blended: only the alternative axes' pixels change.
        faint = canvas.copy()
        for det in doubtful:
            assert det.pose is not None
            if det.pose.alternative is not None:
                length = det.pose.tag_size / 2.0
                draw_axes(faint, det.pose.alternative.tag2cam, camera, length, thickness)
        w = _ALTERNATIVE_WEIGHT
        canvas = np.asarray(cv2.addWeighted(faint, w, canvas, 1.0 - w, 0.0), dtype=np.uint8)
    for placed in place_labels(labels, canvas.shape[:2], font, thickness):
        if placed is None:
            continue
        text, org, _box = placed
        for color, width in (((0, 0, 0), thickness + 2), ((255, 255, 255), thickness)):
            cv2.putText(
                canvas, text, org, cv2.FONT_HERSHEY_SIMPLEX, font, color, width, cv2.LINE_AA
            )  # a dark halo first, so the label reads on any background
    return canvas


def _label_texts(det: Detection, posed: bool) -> list[str]:
    """A tag's label, longest first, then shorter forms for where it does not fit."""
    pose = det.pose
    if pose is None or not posed:
        return [f"{det.id}"]
    theta, phi, psi = pose.orientation.as_angles(degrees=True)
    doubt = " ?" if pose.ambiguous and pose.resolved_by == "single" else ""
    return [
        f"{det.id} {pose.distance:.2f} m th {theta:.0f} ph {phi:.0f} ps {psi:.0f} deg{doubt}",
        f"{det.id} {pose.distance:.2f} m{doubt}",
        f"{det.id}{doubt}",
    ]


Box = tuple[int, int, int, int]


def place_labels(
    labels: list[tuple[list[str], npt.NDArray[np.float64]]],
    shape: tuple[int, ...],
    font: float,
    thickness: int,
) -> list[tuple[str, tuple[int, int], Box] | None]:
    """Where each tag's label goes: never over another label or a tag, never outside the image.

    Each label tries, in order, above its tag, below it, right and left of it, in its long
    form, then in each shorter form (``_label_texts``); a label that fits nowhere is dropped
    (None). Earlier labels are placed first.

    Parameters
    ----------
    labels : list of (texts, corners)
        Each tag's label texts (longest first) and its corners (4, 2).
    shape : tuple
        The image's (height, width).
    font, thickness : float, int
        ``cv2.putText``'s font scale and thickness.

    Returns
    -------
    list
        Per label: (text, baseline origin, box (x0, y0, x1, y1)), or None.
    """
    height, width = int(shape[0]), int(shape[1])
    pad = thickness + 2
    # The tags themselves are taken too: a label never hides a tag.
    taken: list[Box] = [
        (
            int(np.floor(c[:, 0].min())),
            int(np.floor(c[:, 1].min())),
            int(np.ceil(c[:, 0].max())),
            int(np.ceil(c[:, 1].max())),
        )
        for _texts, c in labels
    ]
    out: list[tuple[str, tuple[int, int], Box] | None] = []
    for texts, corners in labels:
        x0, y0 = np.floor(corners.min(axis=0)).astype(int)
        x1, y1 = np.ceil(corners.max(axis=0)).astype(int)
        chosen = None
        for text in texts:
            (w, h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, font, thickness + 2)
            spots = [
                (x0, y0 - pad - base),  # above
                (x0, y1 + pad + h),  # below
                (x1 + pad, (y0 + y1 + h) // 2),  # right
                (x0 - pad - w, (y0 + y1 + h) // 2),  # left
            ]
            for ox, oy in spots:
                box = (int(ox), int(oy - h), int(ox + w), int(oy + base))
                inside = box[0] >= 0 and box[1] >= 0 and box[2] < width and box[3] < height
                if inside and not any(_overlap(box, other) for other in taken):
                    chosen = (text, (int(ox), int(oy)), box)
                    break
            if chosen is not None:
                break
        if chosen is not None:
            taken.append(chosen[2])
        out.append(chosen)
    return out


def _overlap(a: Box, b: Box) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]
