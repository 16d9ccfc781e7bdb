"""The versioned record schema of ``posekit detect`` and ``annotate`` (``docs/output.md``)."""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any, BinaryIO, TextIO

import numpy as np
from scipy.spatial.transform import Rotation

from posekit.detection import Detection
from posekit.errors import InvalidInputError, OutputError
from posekit.layout import Body
from posekit.locate import CameraLocation
from posekit.orientation import Orientation
from posekit.transform import Transform

__all__ = [
    "BODY_SCHEMA",
    "CAMERA_SCHEMA",
    "CSV_COLUMNS",
    "DETECTION_SCHEMA",
    "ParquetWriter",
    "RecordWriter",
    "body_record",
    "camera_record",
    "detection_record",
    "flatten_record",
    "parquet_schema",
    "wpilib_camera_pose",
]

#: Name and version of the record schema; bumped on any incompatible change.
DETECTION_SCHEMA = "posekit.detection/1"
#: The camera record written per image with ``--layout``.
CAMERA_SCHEMA = "posekit.camera/1"
#: The body record written per image and seen layout body with ``--layout``.
BODY_SCHEMA = "posekit.body/1"


def _time(time_s: float | None) -> float | None:
    """A frame time as records hold it: seconds rounded to the microsecond, or None."""
    return None if time_s is None else round(float(time_s), 6)


def _round(values: Any, digits: int = 9) -> Any:
    return np.asarray(values, dtype=np.float64).round(digits).tolist()


def detection_record(
    image: str, frame: int | None, det: Detection, time_s: float | None = None
) -> dict[str, Any]:
    """One JSON-ready record for one detection (``time_s``: the frame's time, docs/output.md)."""
    record: dict[str, Any] = {
        "schema": DETECTION_SCHEMA,
        "image": image,
        "frame": frame,
        "time_s": _time(time_s),
        "family": det.family,
        "id": det.id,
        "corners": _round(det.corners, 6),
        "center": _round(det.center, 6),
        "hamming": det.hamming,
        "decision_margin": None if np.isnan(det.decision_margin) else det.decision_margin,
        "refined": det.refined,
        "tag_size": None,
        "pose": None,
    }
    pose = det.pose
    if pose is not None:
        theta, phi, psi = pose.orientation.as_angles(degrees=True)
        cam = pose.camera_orientation
        c_theta, c_phi, c_psi = cam.as_angles(degrees=True)
        record["tag_size"] = pose.tag_size
        record["pose"] = {
            "tag2cam": {
                "R": _round(pose.tag2cam.R, 12),
                "t": _round(pose.tag2cam.t, 9),
                "rvec": _round(pose.tag2cam.rvec, 12),
                "quat_xyzw": _round(pose.tag2cam.quat, 12),
            },
            "abdfgh": _round(pose.orientation.abdfgh, 12),
            "theta_deg": float(theta),
            "phi_deg": float(phi),
            "psi_deg": float(psi),
            "distance": pose.distance,
            "reprojection_error_px": pose.reprojection_error,
            "ambiguity": pose.ambiguity,
            "ambiguous": pose.ambiguous,
            "resolved_by": pose.resolved_by,
            "alternative": None
            if pose.alternative is None
            else {
                "R": _round(pose.alternative.tag2cam.R, 12),
                "t": _round(pose.alternative.tag2cam.t, 9),
                "rvec": _round(pose.alternative.tag2cam.rvec, 12),
                "reprojection_error_px": pose.alternative.reprojection_error,
            },
            "pnp_agreement_deg": pose.pnp_agreement_deg,
            "camera_in_tag": {
                "position": _round(pose.cam2tag.t, 9),
                "abdfgh": _round(cam.abdfgh, 12),
                "theta_deg": float(c_theta),
                "phi_deg": float(c_phi),
                "psi_deg": float(c_psi),
            },
        }
    return record


#: WPILib's camera axes (x forward, y left, z up) in OpenCV's (x right, y down, z forward):
#: columns are the WPILib axes; ``R_wpilib = R_opencv @ _WPILIB_CAMERA``.
_WPILIB_CAMERA = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def wpilib_camera_pose(cam2world: Transform) -> dict[str, Any]:
    """The camera's pose in WPILib's convention (a ``Pose3d`` as PhotonVision reports it):
    the camera frame's x forward, y left, z up, in the field frame.

    Parameters
    ----------
    cam2world : Transform
        OpenCV camera axes (x right, y down, z forward) to the field frame.

    Returns
    -------
    dict
        ``R``, ``t`` (the camera centre, m), ``quat_wxyz`` (WPILib's order) and ``roll_deg``,
        ``pitch_deg``, ``yaw_deg`` (WPILib's ``Rotation3d``: ``R = Rz(yaw) Ry(pitch) Rx(roll)``).
    """
    R = cam2world.R @ _WPILIB_CAMERA
    x, y, z, w = Transform(R, cam2world.t).quat
    yaw, pitch, roll = Rotation.from_matrix(R).as_euler("ZYX", degrees=True)
    return {
        "R": _round(R, 12),
        "t": _round(cam2world.t, 9),
        "quat_wxyz": _round([w, x, y, z], 12),
        "roll_deg": float(roll),
        "pitch_deg": float(pitch),
        "yaw_deg": float(yaw),
    }


def camera_record(
    image: str,
    frame: int | None,
    located: CameraLocation,
    *,
    wpilib: bool = False,
    time_s: float | None = None,
) -> dict[str, Any]:
    """One JSON-ready record of the camera's pose in a layout's world frame.

    Parameters
    ----------
    image : str
    frame : int or None
    located : CameraLocation
    wpilib : bool
        The world is a WPILib field: add ``cam2field_wpilib`` (:func:`wpilib_camera_pose`).
    time_s : float or None
        The frame's time, seconds.

    Returns
    -------
    dict
    """
    c2w = located.cam2world
    theta, phi, psi = located.orientation.as_angles(degrees=True)
    record = {
        "schema": CAMERA_SCHEMA,
        "image": image,
        "frame": frame,
        "time_s": _time(time_s),
        "cam2world": {
            "R": _round(c2w.R, 12),
            "t": _round(c2w.t, 9),
            "rvec": _round(c2w.rvec, 12),
            "quat_xyzw": _round(c2w.quat, 12),
        },
        "rotation_sigma_deg": _round(located.rotation_sigma_deg, 9),
        "position_sigma": _round(located.position_sigma, 9),
        "abdfgh": _round(located.orientation.abdfgh, 12),
        "theta_deg": float(theta),
        "phi_deg": float(phi),
        "psi_deg": float(psi),
        "tags_used": [f"{f}:{i}" for f, i in located.used],
        "tags_dropped": [f"{f}:{i}" for f, i in located.dropped],
        "residuals_px": {f"{f}:{i}": round(v, 6) for (f, i), v in located.residuals_px.items()},
    }
    if wpilib:
        record["cam2field_wpilib"] = wpilib_camera_pose(c2w)
    return record


def body_record(
    image: str,
    frame: int | None,
    body: Body,
    orientation: Orientation,
    time_s: float | None = None,
) -> dict[str, Any]:
    """One JSON-ready record for one layout body's orientation in the camera frame."""
    theta, phi, psi = orientation.as_angles(degrees=True)
    return {
        "schema": BODY_SCHEMA,
        "image": image,
        "frame": frame,
        "time_s": _time(time_s),
        "body": body.name,
        "tags": {"origin": body.origin, "nose": body.nose, "side": body.side},
        "shape_fitted": body.points is not None,
        "R": _round(orientation.as_matrix(), 12),
        "abdfgh": _round(orientation.abdfgh, 12),
        "theta_deg": float(theta),
        "phi_deg": float(phi),
        "psi_deg": float(psi),
    }


CSV_COLUMNS = (
    ["schema", "image", "frame", "family", "id"]
    + [f"c{i}{axis}" for i in range(4) for axis in "xy"]
    + ["center_x", "center_y", "hamming", "decision_margin", "refined", "tag_size"]
    + [f"R{i}{j}" for i in range(3) for j in range(3)]
    + ["tx", "ty", "tz", "rvec_x", "rvec_y", "rvec_z", "qx", "qy", "qz", "qw"]
    + ["a", "b", "d", "f", "g", "h", "theta_deg", "phi_deg", "psi_deg"]
    + ["distance", "reprojection_error_px", "ambiguity", "pnp_agreement_deg"]
    + ["cam_x", "cam_y", "cam_z", "cam_theta_deg", "cam_phi_deg", "cam_psi_deg"]
    + ["ambiguous", "resolved_by"]
    + [f"alt_R{i}{j}" for i in range(3) for j in range(3)]
    + ["alt_tx", "alt_ty", "alt_tz", "alt_rvec_x", "alt_rvec_y", "alt_rvec_z"]
    + ["alt_reprojection_error_px", "time_s"]
)


def flatten_record(record: dict[str, Any]) -> dict[str, Any]:
    """The CSV row of a record (empty cells where there is no pose)."""
    return {c: ("" if value is None else value) for c, value in _flat(record).items()}


def _flat(record: dict[str, Any]) -> dict[str, Any]:
    """A detection record's CSV columns, None where there is no value."""
    row: dict[str, Any] = {
        k: record.get(k) for k in ("schema", "image", "frame", "family", "id", "time_s")
    }
    for i, (x, y) in enumerate(record["corners"]):
        row[f"c{i}x"], row[f"c{i}y"] = x, y
    row["center_x"], row["center_y"] = record["center"]
    for key in ("hamming", "decision_margin", "refined", "tag_size"):
        row[key] = record.get(key)
    pose = record.get("pose")
    if pose:
        t2c = pose["tag2cam"]
        for i in range(3):
            for j in range(3):
                row[f"R{i}{j}"] = t2c["R"][i][j]
        row["tx"], row["ty"], row["tz"] = t2c["t"]
        row["rvec_x"], row["rvec_y"], row["rvec_z"] = t2c["rvec"]
        row["qx"], row["qy"], row["qz"], row["qw"] = t2c["quat_xyzw"]
        for key, value in zip("abdfgh", pose["abdfgh"], strict=True):
            row[key] = value
        for key in (
            "theta_deg",
            "phi_deg",
            "psi_deg",
            "distance",
            "reprojection_error_px",
            "ambiguity",
            "pnp_agreement_deg",
        ):
            row[key] = pose[key]
        cam = pose["camera_in_tag"]
        row["cam_x"], row["cam_y"], row["cam_z"] = cam["position"]
        for key in ("theta_deg", "phi_deg", "psi_deg"):
            row[f"cam_{key}"] = cam[key]
        row["ambiguous"], row["resolved_by"] = pose["ambiguous"], pose["resolved_by"]
        alt = pose["alternative"]
        if alt:
            for i in range(3):
                for j in range(3):
                    row[f"alt_R{i}{j}"] = alt["R"][i][j]
            row["alt_tx"], row["alt_ty"], row["alt_tz"] = alt["t"]
            row["alt_rvec_x"], row["alt_rvec_y"], row["alt_rvec_z"] = alt["rvec"]
            row["alt_reprojection_error_px"] = alt["reprojection_error_px"]
    return {c: row.get(c) for c in CSV_COLUMNS}


#: Records are trees of dicts, lists and numbers: no cycles to check for.
_JSON = json.JSONEncoder(separators=(",", ":"), check_circular=False)


class RecordWriter:
    """Write records as JSON Lines or CSV (with a header) to a text stream."""

    def __init__(self, stream: TextIO, fmt: str = "jsonl") -> None:
        if fmt not in ("jsonl", "csv"):
            raise InvalidInputError(f"Expected format 'jsonl' or 'csv', got {fmt!r}.")
        self.stream = stream
        self.format = fmt
        self.count = 0
        self._csv: csv.DictWriter[str] | None = None
        if fmt == "csv":
            self._csv = csv.DictWriter(stream, fieldnames=CSV_COLUMNS, lineterminator="\n")
            self._csv.writeheader()

    def write(self, records: Iterable[dict[str, Any]]) -> None:
        for record in records:
            if self._csv is not None and record.get("schema") != DETECTION_SCHEMA:
                continue  # CSV rows are detections; camera and body records need JSON Lines
            if self._csv is not None:
                self._csv.writerow(flatten_record(record))
            else:
                self.stream.write(_JSON.encode(record) + "\n")
            self.count += 1


#: Parquet column types by CSV column (docs/output.md): these are strings, integers and booleans;
#: every other column is float64. Empty CSV cells are nulls.
PARQUET_STRINGS = ("schema", "image", "family", "resolved_by")
PARQUET_INTEGERS = ("frame", "id", "hamming")
PARQUET_BOOLEANS = ("refined", "ambiguous")

#: Rows per Parquet row group: the writer holds at most this many rows.
PARQUET_ROW_GROUP = 16384


class ParquetWriter:
    """Write detection records as Parquet rows: the CSV columns, typed (needs pyarrow, the
    ``posekit[parquet]`` extra). Camera and body records are not rows; use JSON Lines.

    ``sink`` is a path or a binary stream. :meth:`close` writes the file's footer.
    """

    def __init__(self, sink: str | Path | BinaryIO) -> None:
        try:
            import pyarrow as pa
            import pyarrow.parquet as pq
        except ImportError as exc:
            raise OutputError(
                f"Parquet output needs pyarrow ({exc}): pip install 'posekit[parquet]'."
            ) from exc
        self._pa = pa
        self.schema = parquet_schema()
        self._writer = pq.ParquetWriter(sink, self.schema, compression="zstd")
        self._rows: list[dict[str, Any]] = []
        self.count = 0

    def write(self, records: Iterable[dict[str, Any]]) -> None:
        for record in records:
            if record.get("schema") != DETECTION_SCHEMA:
                continue
            self._rows.append(_flat(record))
            self.count += 1
            if len(self._rows) >= PARQUET_ROW_GROUP:
                self._flush()

    def _flush(self) -> None:
        if self._rows:
            table = self._pa.Table.from_pylist(self._rows, schema=self.schema)
            self._writer.write_table(table)
            self._rows = []

    def close(self) -> None:
        """Write what is buffered and the footer."""
        self._flush()
        self._writer.close()


def parquet_schema() -> Any:
    """The ``pyarrow.Schema`` of :class:`ParquetWriter`'s rows."""
    import pyarrow as pa

    def kind(column: str) -> Any:
        if column in PARQUET_STRINGS:
            return pa.string()
        if column in PARQUET_INTEGERS:
            return pa.int64()
        if column in PARQUET_BOOLEANS:
            return pa.bool_()
        return pa.float64()

    return pa.schema([(column, kind(column)) for column in CSV_COLUMNS])


def read_jsonl(stream: io.TextIOBase | TextIO) -> Iterator[dict[str, Any]]:
    """Records back from a JSON Lines stream."""
    for line in stream:
        if line.strip():
            yield json.loads(line)
