"""Tag layouts: where tags sit in a world frame, read from YAML or JSON (``docs/layouts.md``).

A tag's pose is ``tag2world``. Its orientation may be written the posekit way, as the world
coordinates of the tag's centre, a *nose* point (towards the printed right, the tag's +x) and a
*side* point (towards the printed top, +y): what a person can measure with a tape. Or as a
quaternion, or as a,b,d,f,g,h.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from posekit.errors import InvalidInputError, LayoutError
from posekit.families import get_family, opencv_dictionary
from posekit.orientation import Orientation
from posekit.pose import tag_object_points
from posekit.transform import Transform
from posekit.validation import FloatArray

__all__ = ["Body", "Layout", "LayoutTag"]

TagKey = tuple[str, int]

#: FRC's field tags (2024 on): family and the black square's side, 6.5 inches.
WPILIB_FAMILY = "tag36h11"
WPILIB_TAG_SIZE = 0.1651
#: Columns: posekit's tag axes (right, up, out) in a WPILib tag pose (X out, Y right, Z up).
_WPILIB = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


@dataclass(frozen=True, eq=False)
class LayoutTag:
    """One tag of a layout: family, id, size (metres, ``docs/conventions.md``), ``tag2world``,
    and, for a mapped tag (``posekit map``), the (6, 6) ``covariance`` of its pose: rotation
    about world x, y, z (radians), then position along them (metres)."""

    family: str
    id: int
    size: float
    tag2world: Transform
    covariance: FloatArray | None = field(default=None, compare=False, repr=False)

    @property
    def key(self) -> TagKey:
        return (self.family, self.id)

    def corners_world(self) -> FloatArray:
        """The detection corners in world coordinates, posekit's corner order, (4, 3).

        Returns
        -------
        ndarray, shape (4, 3)
        """
        return self.tag2world.apply(tag_object_points(self.size))


@dataclass(frozen=True)
class Body:
    """A rigid body carrying three tags: its orientation follows from their positions
    (``posekit.body_orientation``): nose direction from ``origin`` to ``nose``, roll from
    ``side``."""

    name: str
    origin: int
    nose: int
    side: int
    #: The three tag centres in the body's own frame (metres), by id, when known: then
    #: ``body_orientation`` fits the measured positions to this shape.
    points: Mapping[int, FloatArray] | None = None


@dataclass(frozen=True, eq=False)
class Layout:
    """Tags with known poses in one world frame, and bodies declared by three tag ids."""

    tags: Mapping[TagKey, LayoutTag]
    source: str = "<layout>"
    bodies: Mapping[str, Body] = field(default_factory=dict)
    #: The world frame: ``"layout"`` (the file's), ``"board"`` (an OpenCV board's) or
    #: ``"wpilib"`` (the FRC field, NWU): camera records then also carry WPILib's camera axes.
    world: str = "layout"

    def __len__(self) -> int:
        return len(self.tags)

    def __iter__(self) -> Iterator[LayoutTag]:
        return iter(self.tags.values())

    def __contains__(self, key: object) -> bool:
        return key in self.tags

    def __getitem__(self, key: TagKey) -> LayoutTag:
        return self.tags[key]

    @classmethod
    def from_file(cls, path: str | Path) -> Layout:
        """Read a layout from YAML (``.yaml``/``.yml``) or JSON (``.json``).

        Parameters
        ----------
        path : str or Path
            posekit's layout format, an OpenCV board description or a WPILib field layout
            (``docs/layouts.md``).

        Returns
        -------
        Layout

        Raises
        ------
        LayoutError
            Naming the file, the tag and what was expected.
        """
        from posekit.camera_files import load_tree

        file = Path(path)
        data = load_tree(file, "layout", LayoutError)
        try:
            return cls.from_dict(data, source=str(file))
        except LayoutError:
            raise
        except (TypeError, ValueError, KeyError, AttributeError, OverflowError) as exc:
            raise LayoutError(f"{file}: not a layout posekit reads ({exc}).") from exc

    @classmethod
    def from_dict(cls, data: Any, *, source: str = "<layout>") -> Layout:
        """From a mapping ``{"family": ..., "size": ..., "tags": [{"id", ...}, ...]}``.

        ``family`` and ``size`` at the top are defaults for the tags. Each tag gives ``center``
        and one of: ``nose`` and ``side`` (world points), ``quat_xyzw``, ``abdfgh``.

        Parameters
        ----------
        data : mapping
            As a layout file holds it (``docs/layouts.md``); ``{"board": {...}}`` and WPILib's
            ``{"tags": ..., "field": ...}`` are read too.
        source : str
            What to call the mapping in error messages (the file it came from).

        Returns
        -------
        Layout

        Raises
        ------
        LayoutError
        """
        if isinstance(data, Mapping) and isinstance(data.get("board"), Mapping):
            return cls.from_board(**_board_arguments(data["board"], source), source=source)
        if isinstance(data, Mapping) and "field" in data and isinstance(data.get("tags"), list):
            return cls.from_wpilib(data, source=source)
        if not isinstance(data, Mapping) or not isinstance(
            data.get("tags", [] if "bodies" in data else None), list
        ):
            raise LayoutError(
                f"{source}: expected a mapping with a list under 'tags' (or a 'board')."
            )
        tags: dict[TagKey, LayoutTag] = {}
        for index, entry in enumerate(data.get("tags", [])):
            tag = _read_tag(entry, data, f"{source}: tags[{index}]")
            if tag.key in tags:
                raise LayoutError(
                    f"{source}: tags[{index}]: duplicate tag {tag.family} id {tag.id}."
                )
            tags[tag.key] = tag
        bodies = _read_bodies(data.get("bodies", []), source)
        if not tags and not bodies:
            raise LayoutError(f"{source}: expected at least one tag or body, got none.")
        return cls(tags, source, bodies)

    @classmethod
    def from_board(
        cls,
        *,
        kind: str,
        family: str,
        size: tuple[int, int],
        marker_length: float,
        spacing: float,
        first_id: int = 0,
        source: str = "<board>",
    ) -> Layout:
        """An OpenCV board from its parameters, in OpenCV's board frame.

        ``kind`` is ``"grid"`` (``cv2.aruco.GridBoard(size, marker_length, spacing)``: markers
        across and down, the gap between markers) or ``"charuco"``
        (``cv2.aruco.CharucoBoard(size, spacing, marker_length)``: squares across and down,
        the square's side). The world frame is the board's: origin at its top-left, x right,
        y down, z into the board. Marker ids start at ``first_id``.

        Parameters
        ----------
        kind : {"grid", "charuco"}
        family : str
            The board's dictionary, a posekit family name.
        size : (int, int)
            Markers (grid) or squares (charuco) across and down.
        marker_length : float
            The markers' side, metres.
        spacing : float
            The gap between markers (grid) or the squares' side (charuco), metres.
        first_id : int
        source : str
            What to call the board in error messages.

        Returns
        -------
        Layout
        """
        fam = get_family(family)
        dictionary = opencv_dictionary(fam)
        board: Any
        if kind == "grid":
            count = size[0] * size[1]
            ids = np.arange(first_id, first_id + count, dtype=np.int32)
            board = cv2.aruco.GridBoard(size, marker_length, spacing, dictionary, ids)
        elif kind == "charuco":
            count = (size[0] * size[1]) // 2
            ids = np.arange(first_id, first_id + count, dtype=np.int32)
            board = cv2.aruco.CharucoBoard(size, spacing, marker_length, dictionary, ids)
        else:
            raise LayoutError(f"{source}: expected board type 'grid' or 'charuco', got {kind!r}.")
        tags: dict[TagKey, LayoutTag] = {}
        markers = np.asarray(board.getIds()).ravel()
        for marker, points in zip(markers, board.getObjPoints(), strict=True):
            # OpenCV's corners as it draws the marker, turned to the family's upright order.
            c = np.roll(np.asarray(points, dtype=np.float64).reshape(4, 3), -fam.opencv_turns, 0)
            # OpenCV keeps board points in float32: their sides are square to about 1e-6 only,
            # so the frame is made exactly orthonormal (x along the top side, z its normal).
            x, y = c[1] - c[0], c[0] - c[3]
            x = x / np.linalg.norm(x)
            z = np.cross(x, y)
            z /= np.linalg.norm(z)
            R = np.column_stack([x, np.cross(z, x), z])
            key = (fam.name, int(marker))
            tags[key] = LayoutTag(fam.name, int(marker), marker_length, Transform(R, c.mean(0)))
        return cls(tags, source, world="board")

    @classmethod
    def from_wpilib(
        cls,
        data: Mapping[str, Any],
        *,
        family: str = WPILIB_FAMILY,
        size: float = WPILIB_TAG_SIZE,
        source: str = "<wpilib>",
    ) -> Layout:
        """WPILib's ``AprilTagFieldLayout`` JSON: ``{"tags": [{"ID", "pose": {"translation":
        {"x", "y", "z"}, "rotation": {"quaternion": {"W", "X", "Y", "Z"}}}}], "field": ...}``.

        The world is WPILib's field frame (NWU, metres). A WPILib tag pose has a zero rotation
        for a tag upright and facing +x: its X is the face normal, Y the printed right, Z up.
        posekit's tag frame (x right, y up, z out of the face) is that frame's (Y, Z, X).
        The JSON carries neither family nor size: FRC's are tag36h11 and 6.5 in (0.1651 m).

        Parameters
        ----------
        data : mapping
            The parsed JSON.
        family : str
        size : float
            The tags' family and side (metres), which the JSON does not carry.
        source : str
            What to call the layout in error messages.

        Returns
        -------
        Layout
            In WPILib's field frame.
        """
        tags: dict[TagKey, LayoutTag] = {}
        fam = get_family(family).name
        for index, entry in enumerate(data["tags"]):
            where = f"{source}: tags[{index}]"
            try:
                marker = int(entry["ID"])
                move = entry["pose"]["translation"]
                turn = entry["pose"]["rotation"]["quaternion"]
                centre = np.array([move["x"], move["y"], move["z"]], dtype=np.float64)
                quat = np.array([turn["X"], turn["Y"], turn["Z"], turn["W"]], dtype=np.float64)
                wpilib2field = Orientation.from_quat(quat).as_matrix()
            except (KeyError, TypeError, ValueError) as exc:
                raise LayoutError(
                    f"{where}: expected 'ID' and 'pose' with 'translation' x, y, z and "
                    f"'rotation' 'quaternion' W, X, Y, Z ({type(exc).__name__}: {exc})."
                ) from exc
            if (fam, marker) in tags:
                raise LayoutError(f"{where}: duplicate tag {fam} id {marker}.")
            tags[(fam, marker)] = LayoutTag(
                fam, marker, size, Transform(wpilib2field @ _WPILIB, centre)
            )
        if not tags:
            raise LayoutError(f"{source}: expected at least one tag, got none.")
        return cls(tags, source, world="wpilib")

    def as_dict(self) -> dict[str, Any]:
        """The layout as a mapping that :meth:`from_dict` reads back (centre, nose, side).

        Returns
        -------
        dict
            ``{"tags": [{"family", "id", "size", "center", "nose", "side"}, ...]}`` (and the
            bodies), JSON- and YAML-ready.
        """
        out = []
        for tag in self:
            R, t = tag.tag2world.R, tag.tag2world.t
            half = tag.size / 2.0
            entry: dict[str, Any] = {
                "family": tag.family,
                "id": tag.id,
                "size": tag.size,
                "center": t.tolist(),
                "nose": (t + half * R[:, 0]).tolist(),
                "side": (t + half * R[:, 1]).tolist(),
            }
            if tag.covariance is not None:
                entry["covariance"] = np.asarray(tag.covariance).tolist()
            out.append(entry)
        return {"tags": out}


def _read_bodies(entries: Any, source: str) -> dict[str, Body]:
    """``bodies: [{name, origin, nose, side, points?}, ...]``: three distinct tag ids per body."""
    if not isinstance(entries, list):
        raise LayoutError(f"{source}: expected 'bodies' to be a list.")
    bodies: dict[str, Body] = {}
    for index, entry in enumerate(entries):
        where = f"{source}: bodies[{index}]"
        try:
            body = Body(
                str(entry["name"]), int(entry["origin"]), int(entry["nose"]), int(entry["side"])
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise LayoutError(
                f"{where}: expected 'name' and integer tag ids 'origin', 'nose', 'side'."
            ) from exc
        if len({body.origin, body.nose, body.side}) != 3:
            raise LayoutError(f"{where} ({body.name}): expected three different tag ids.")
        if "points" in entry:
            body = replace(body, points=_read_body_points(entry["points"], body, where))
        if body.name in bodies:
            raise LayoutError(f"{where}: duplicate body {body.name!r}.")
        bodies[body.name] = body
    return bodies


def _read_body_points(raw: Any, body: Body, where: str) -> dict[int, FloatArray]:
    """``points: {id: [x, y, z], ...}``: the body's three tag centres in its own frame."""
    ids = (body.origin, body.nose, body.side)
    try:
        points = {int(k): np.asarray(v, dtype=np.float64) for k, v in dict(raw).items()}
    except (TypeError, ValueError) as exc:
        raise LayoutError(
            f"{where} ({body.name}): expected 'points' to map ids to [x, y, z]."
        ) from exc
    if sorted(points) != sorted(ids):
        raise LayoutError(
            f"{where} ({body.name}): expected 'points' for ids {list(ids)}, got {sorted(points)}."
        )
    for i, point in points.items():
        if point.shape != (3,) or not np.isfinite(point).all():
            raise LayoutError(f"{where} ({body.name}): expected points[{i}] to be [x, y, z].")
    if (
        min(np.linalg.norm(points[a] - points[b]) for a, b in ((ids[0], ids[1]), (ids[0], ids[2])))
        < 1e-6
        or np.linalg.norm(
            np.cross(points[ids[1]] - points[ids[0]], points[ids[2]] - points[ids[0]])
        )
        < 1e-12
    ):
        raise LayoutError(f"{where} ({body.name}): expected three points not on one line.")
    return points


def _board_arguments(board: Mapping[str, Any], source: str) -> dict[str, Any]:
    """``from_board``'s arguments from a layout file's ``board`` mapping."""
    where = f"{source}: board"
    kind = str(board.get("type", ""))
    try:
        if kind == "grid":
            size = (int(board["markers_x"]), int(board["markers_y"]))
            spacing = float(board["separation"])
        elif kind == "charuco":
            size = (int(board["squares_x"]), int(board["squares_y"]))
            spacing = float(board["square_length"])
        else:
            raise LayoutError(f"{where}: expected 'type' to be 'grid' or 'charuco', got {kind!r}.")
        arguments: dict[str, Any] = {
            "kind": kind,
            "family": str(board["dictionary"]),
            "size": size,
            "marker_length": float(board["marker_length"]),
            "spacing": spacing,
            "first_id": int(board.get("first_id", 0)),
        }
    except (KeyError, TypeError, ValueError) as exc:
        raise LayoutError(f"{where}: missing or non-numeric field ({exc}).") from exc
    if min(size) < 1 or not (arguments["marker_length"] > 0 and spacing > 0):
        raise LayoutError(f"{where}: expected positive counts and lengths.")
    try:
        get_family(arguments["family"])
    except InvalidInputError as exc:
        raise LayoutError(f"{where}: {exc}") from exc
    return arguments


def _vector(entry: Mapping[str, Any], key: str, length: int, where: str) -> FloatArray:
    value = np.asarray(entry[key], dtype=np.float64) if key in entry else None
    if value is None or value.shape != (length,) or not np.isfinite(value).all():
        got = "nothing" if value is None else f"{entry[key]!r}"
        raise LayoutError(f"{where}: expected '{key}' to be {length} finite numbers, got {got}.")
    return value


def _read_tag(entry: Any, defaults: Mapping[str, Any], where: str) -> LayoutTag:
    if not isinstance(entry, Mapping):
        raise LayoutError(f"{where}: expected a mapping, got {type(entry).__name__}.")
    try:
        family = get_family(str(entry.get("family", defaults.get("family", "tag36h11")))).name
    except InvalidInputError as exc:
        raise LayoutError(f"{where}: {exc}") from exc
    try:
        marker = int(entry["id"])
        size = float(entry.get("size", defaults.get("size", float("nan"))))
    except (KeyError, TypeError, ValueError) as exc:
        raise LayoutError(f"{where}: expected an integer 'id' and a numeric 'size'.") from exc
    where = f"{where} ({family} id {marker})"
    if not (np.isfinite(size) and size > 0):
        raise LayoutError(f"{where}: expected 'size' (here or at the top) > 0 metres.")
    center = _vector(entry, "center", 3, where)
    given = [k for k in ("nose", "quat_xyzw", "abdfgh") if k in entry]
    if len(given) != 1:
        raise LayoutError(
            f"{where}: expected exactly one of 'nose' with 'side', 'quat_xyzw' or 'abdfgh', "
            f"got {given or 'none'}."
        )
    try:
        if given[0] == "nose":
            nose = _vector(entry, "nose", 3, where) - center
            side = _vector(entry, "side", 3, where) - center
            orientation = Orientation.from_points(nose, side)
        elif given[0] == "quat_xyzw":
            orientation = Orientation.from_quat(_vector(entry, "quat_xyzw", 4, where))
        else:
            orientation = Orientation.from_abdfgh(_vector(entry, "abdfgh", 6, where))
    except InvalidInputError as exc:
        raise LayoutError(f"{where}: {exc}") from exc
    covariance = None
    if "covariance" in entry:
        try:
            covariance = np.array(entry["covariance"], dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise LayoutError(f"{where}: expected 'covariance' as 6 rows of 6 numbers.") from exc
        if covariance.shape != (6, 6) or not np.isfinite(covariance).all():
            raise LayoutError(
                f"{where}: expected 'covariance' as 6 rows of 6 numbers, got shape "
                f"{covariance.shape}."
            )
    return LayoutTag(family, marker, size, Transform(orientation.as_matrix(), center), covariance)
