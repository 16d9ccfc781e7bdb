"""Calibration files as the tools that write them write them (``docs/cameras.md``).

One reader per tool, each recognised by its keys: OpenCV ``FileStorage`` (the calibration
sample's ``out_camera_data`` in its old and new spellings, and the Python tutorials' dumps),
ROS ``camera_info`` (ROS 1 YAML, ``rostopic``/``ros2 topic echo`` dumps), Kalibr camchains
(also with OpenVINS's ``%YAML:1.0`` header), PhotonVision's calibration JSON, ViSP's XML and
JSON, and posekit's own JSON. A file that names a lens distortion posekit does not read is
refused naming the key, never read as distortion-free. Every failure is a
:class:`~posekit.errors.CameraFileError` naming the file and the key.
"""

from __future__ import annotations

import json
import math
import re
import xml.etree.ElementTree as ET
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from posekit.errors import CameraFileError, PosekitError

__all__ = ["MAX_FILE_BYTES", "MAX_NODES", "load_tree", "read_camera"]

#: Calibration and layout files larger than this are refused unread.
MAX_FILE_BYTES = 32 << 20
#: Nodes a YAML document may expand to (aliases counted where they are used): a "billion
#: laughs" file is refused before it is built.
MAX_NODES = 1_000_000

#: Distortion model names -> posekit's two models (ROS, OpenCV scripts, Kalibr).
MODEL_NAMES: dict[str, str] = {
    "plumb_bob": "pinhole",
    "rational_polynomial": "pinhole",
    "radtan": "pinhole",
    "pinhole": "pinhole",
    "opencv": "pinhole",
    "none": "pinhole",
    "equidistant": "fisheye",
    "fisheye": "fisheye",
    "kannala_brandt": "fisheye",
}
_PINHOLE_SIZES = (0, 4, 5, 8, 12, 14)

#: Keys each quantity may have, in the order tried (every spelling seen in the tools' files).
_K_KEYS = ("camera_matrix", "cameraMatrix", "Camera_Matrix", "K", "k", "intrinsic_matrix", "mtx")
_DIST_KEYS = (
    "distortion_coefficients",
    "Distortion_Coefficients",
    "dist_coeffs",
    "distCoeffs",
    "distortion_coeffs",
    "dist_coeff",
    "dist",
    "D",
    "d",
)
_WIDTH_KEYS = ("image_width", "image_Width", "width", "imageWidth")
_HEIGHT_KEYS = ("image_height", "image_Height", "height", "imageHeight")
_MODEL_KEYS = ("distortion_model", "model")
#: Plain per-coefficient keys (``{"fx", ..., "k1", "k2", "p1", "p2", "k3"}``), OpenCV's order.
_COEFF_KEYS = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")
#: A key that names lens distortion; one no reader consumed makes the file refused.
_DISTORTION_WORDS = re.compile(
    r"dist|^(d|k[1-9]|p[12]|kud|kdu|xi|alpha|beta|lensmodel)$", re.IGNORECASE
)


# Loading ---------------------------------------------------------------------------------------


def load_tree(file: Path, kind: str = "camera", error: type[PosekitError] = CameraFileError) -> Any:
    """The file's content as plain Python (dicts, lists, numbers, strings, arrays).

    YAML through a safe loader that refuses more than :data:`MAX_NODES` expanded nodes;
    ``%YAML:1.0`` files (OpenCV's dialect) and OpenCV XML through ``cv2.FileStorage``; other
    XML through ElementTree with entity declarations refused; JSON without NaN or Infinity.
    Of a YAML stream (``ros2 topic echo`` ends each message with ``---``) the first document
    is read. Every failure raises ``error`` naming the file.
    """
    try:
        return _load_tree(file, kind)
    except CameraFileError as exc:
        if error is CameraFileError:
            raise
        raise error(str(exc)) from exc


def _load_tree(file: Path, kind: str) -> Any:
    if not file.is_file():
        raise CameraFileError(f"{file}: no such {kind} file.")
    try:
        size = file.stat().st_size
        if size > MAX_FILE_BYTES:
            raise CameraFileError(
                f"{file}: expected a {kind} file of at most {MAX_FILE_BYTES >> 20} MiB, "
                f"got {size} bytes."
            )
        raw = file.read_bytes()
    except OSError as exc:
        raise CameraFileError(f"{file}: cannot read {kind} file: {exc.strerror}.") from exc
    if b"\0" in raw:
        raise CameraFileError(f"{file}: a binary file, not a {kind} file.")
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise CameraFileError(f"{file}: not UTF-8 text (byte {exc.start}).") from exc
    head = text.lstrip()
    if head.startswith("<"):
        return _load_xml(file, text)
    if head.startswith("%YAML:"):
        return _load_filestorage(file)
    if file.suffix.lower() == ".json" or head.startswith(("{", "[")):
        try:
            return json.loads(text, parse_constant=_no_constant)
        except json.JSONDecodeError as exc:
            if file.suffix.lower() == ".json":
                raise CameraFileError(
                    f"{file}: not valid JSON (line {exc.lineno}: {exc.msg})."
                ) from exc
        except (ValueError, RecursionError) as exc:
            raise CameraFileError(f"{file}: not valid JSON ({exc}).") from exc
    return _load_yaml(file, text)


def _no_constant(name: str) -> float:
    raise ValueError(f"{name} is not a number a calibration holds")


class _Loader(yaml.SafeLoader):
    """PyYAML's safe loader, with OpenCV's ``!!opencv-matrix`` tag read as a plain map."""


def _opencv_matrix(loader: yaml.SafeLoader, node: yaml.MappingNode) -> dict[Any, Any]:
    return loader.construct_mapping(node, deep=True)


_Loader.add_constructor("tag:yaml.org,2002:opencv-matrix", _opencv_matrix)


def _expanded_size(node: yaml.Node, memo: dict[int, int]) -> int:
    """Nodes the document becomes once every alias is expanded (without expanding it)."""
    key = id(node)
    if key in memo:
        return memo[key]
    memo[key] = 1  # a recursive alias counts once while it is being measured
    total = 1
    if isinstance(node, yaml.SequenceNode):
        total += sum(_expanded_size(child, memo) for child in node.value)
    elif isinstance(node, yaml.MappingNode):
        total += sum(_expanded_size(k, memo) + _expanded_size(v, memo) for k, v in node.value)
    memo[key] = min(total, MAX_NODES + 1)
    return memo[key]


def _load_yaml(file: Path, text: str) -> Any:
    try:
        loader = _Loader(text)
    except yaml.YAMLError as exc:  # the reader checks the characters first
        raise CameraFileError(f"{file}: not valid YAML ({_one_line(exc)}).") from exc
    try:
        node = None
        while node is None and loader.check_node():
            node = loader.get_node()
        if node is None:
            return None
        if _expanded_size(node, {}) > MAX_NODES:
            raise CameraFileError(
                f"{file}: expected at most {MAX_NODES} YAML nodes once aliases are expanded, "
                "got more (an alias bomb?)."
            )
        return loader.construct_document(node)
    except yaml.YAMLError as exc:
        raise CameraFileError(f"{file}: not valid YAML ({_one_line(exc)}).") from exc
    except RecursionError as exc:
        raise CameraFileError(f"{file}: YAML nested too deeply.") from exc
    finally:
        loader.dispose()


def _load_xml(file: Path, text: str) -> Any:
    if "<!DOCTYPE" in text or "<!ENTITY" in text:
        raise CameraFileError(f"{file}: XML with a DOCTYPE or entities is not read.")
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise CameraFileError(f"{file}: not valid XML ({exc}).") from exc
    if root.tag == "opencv_storage":
        return _load_filestorage(file)
    return _xml_value(root)


def _xml_value(element: ET.Element) -> Any:
    """An element as a string (a leaf) or a dict of its children (repeated tags as lists)."""
    children = list(element)
    if not children:
        return (element.text or "").strip()
    out: dict[str, Any] = {}
    for child in children:
        value = _xml_value(child)
        if child.tag in out:
            if not isinstance(out[child.tag], _Many):
                out[child.tag] = _Many([out[child.tag]])
            out[child.tag].append(value)
        else:
            out[child.tag] = value
    return out


class _Many(list[Any]):
    """Repeated XML elements of one tag (a list the XML spelled, not a value)."""


def _load_filestorage(file: Path) -> Any:
    try:
        fs = cv2.FileStorage(str(file), cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_FORMAT_AUTO)
    except (cv2.error, SystemError) as exc:
        raise CameraFileError(
            f"{file}: not a file OpenCV's FileStorage can parse ({_one_line(exc)})."
        ) from exc
    try:
        if not fs.isOpened():
            raise CameraFileError(f"{file}: not a file OpenCV's FileStorage can parse.")
        return _node_value(fs.root(), file, "")
    finally:
        fs.release()


def _node_value(node: Any, file: Path, where: str) -> Any:
    try:
        if node.isMap():
            keys = list(node.keys())
            if {"rows", "cols", "data"} <= set(keys):
                return node.mat()  # an opencv-matrix
            return {k: _node_value(node.getNode(k), file, k) for k in keys}
        if node.isSeq():
            return [_node_value(node.at(i), file, where) for i in range(node.size())]
        if node.isString():
            return node.string()
        if node.isInt():
            return int(node.real())
        if node.isReal():
            return node.real()
        return None
    except (cv2.error, SystemError) as exc:
        raise CameraFileError(
            f"{file}: key '{where}': expected an OpenCV matrix of numbers, got a node OpenCV "
            f"cannot read ({_one_line(exc)})."
        ) from exc


def _one_line(exc: BaseException) -> str:
    lines = [line.strip() for line in str(exc).strip().splitlines() if line.strip()]
    return lines[-1] if lines else type(exc).__name__


# Reading ---------------------------------------------------------------------------------------


class _Reader:
    """Read values from one mapping, remembering the keys read (for the distortion rule)."""

    def __init__(self, data: Mapping[str, Any], file: Path, where: str = "") -> None:
        self.data, self.file, self.where = data, file, where
        self.used: set[str] = set()

    def fail(self, key: str, message: str) -> CameraFileError:
        return CameraFileError(f"{self.file}: key '{self.where}{key}': {message}")

    def first(self, keys: tuple[str, ...]) -> tuple[str, Any] | None:
        for key in keys:
            if key in self.data:
                self.used.add(key)
                return key, self.data[key]
        return None

    def number(self, key: str, value: Any) -> float:
        self.used.add(key)
        if isinstance(value, bool):
            raise self.fail(key, f"expected a number, got {value!r}.")
        try:
            number = float(value)
        except (TypeError, ValueError, OverflowError) as exc:
            raise self.fail(key, f"expected a number, got {_short(value)}.") from exc
        if not math.isfinite(number):
            raise self.fail(key, f"expected a finite number, got {value!r}.")
        return number

    def need(self, key: str) -> float:
        if key not in self.data:
            raise self.fail(key, "expected a number, got none.")
        return self.number(key, self.data[key])

    def size(self, key: str, value: Any) -> int | None:
        if value is None:
            return None
        number = self.number(key, value)
        if number != int(number) or number <= 0:
            raise self.fail(key, f"expected a positive integer, got {value!r}.")
        return int(number)

    def count(self, key: str, value: Any) -> int:
        number = self.number(key, value)
        if number != int(number) or number < 0:
            raise self.fail(key, f"expected an integer >= 0, got {value!r}.")
        return int(number)

    def matrix(self, key: str, value: Any) -> np.ndarray[Any, np.dtype[np.float64]]:
        """An array from a list, an OpenCV/ROS/PhotonVision ``{rows, cols, data}`` map or an
        array; ``data`` longer than ``rows x cols`` is cut to it, as ROS reads it."""
        self.used.add(key)
        rows = cols = None
        if isinstance(value, Mapping):
            if "data" not in value:
                raise self.fail(key, "expected a 'data' list, got none.")
            rows, cols, value = value.get("rows"), value.get("cols"), value["data"]
        try:
            array = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError, OverflowError) as exc:
            raise self.fail(key, f"expected numbers, got {_short(value)}.") from exc
        if rows is not None and cols is not None:
            shape = (self.count(f"{key}.rows", rows), self.count(f"{key}.cols", cols))
            count = shape[0] * shape[1]
            if array.size < count:
                raise self.fail(
                    key, f"expected rows x cols = {rows} x {cols} numbers, got {array.size}."
                )
            array = array.reshape(-1)[:count].reshape(shape)
        if not np.isfinite(array).all():
            raise self.fail(key, "expected finite numbers, got NaN or inf.")
        return array

    def check_distortion_read(self) -> None:
        for key in self.data:
            if key not in self.used and _DISTORTION_WORDS.search(str(key)):
                raise self.fail(
                    str(key),
                    "names a lens distortion posekit does not read; refusing to read the "
                    "camera as distortion-free (docs/cameras.md lists what is read).",
                )


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


#: What a reader gives: K, distortion, width, height, model.
CameraParts = tuple[Any, Any, int | None, int | None, str]


def _model_of(r: _Reader) -> str:
    entry = r.first(_MODEL_KEYS)
    if entry is None or entry[1] in (None, ""):
        return "pinhole"
    key, value = entry
    name = str(value).lower()
    if name not in MODEL_NAMES:
        raise r.fail(key, f"expected one of {', '.join(sorted(MODEL_NAMES))}, got {value!r}.")
    return MODEL_NAMES[name]


def _dist_of(r: _Reader, model: str) -> np.ndarray[Any, np.dtype[np.float64]]:
    entry = r.first(_DIST_KEYS)
    if entry is not None and entry[1] is not None:
        key, dist = entry[0], r.matrix(*entry).reshape(-1)
    elif any(k in r.data for k in _COEFF_KEYS):
        # One key per coefficient: as many as the last one given, padded to an OpenCV size.
        last = max(i + 1 for i, k in enumerate(_COEFF_KEYS) if k in r.data)
        count = next(n for n in _PINHOLE_SIZES if n >= last)
        key, dist = "k1", np.zeros(count)
        for i, name in enumerate(_COEFF_KEYS[:count]):
            if name in r.data:
                dist[i] = r.number(name, r.data[name])
    else:
        return np.zeros(0)
    allowed = (0, 4) if model == "fisheye" else _PINHOLE_SIZES
    if dist.size not in allowed:
        wanted = "4" if model == "fisheye" else "0, 4, 5, 8, 12 or 14"
        raise r.fail(key, f"expected {wanted} coefficients for the {model} model, got {dist.size}.")
    return dist


def _generic(r: _Reader) -> CameraParts:
    """OpenCV FileStorage/JSON, ROS camera_info (files and echo dumps), tutorial dumps, and
    posekit's plain ``{fx, fy, cx, cy}`` JSON."""
    model = _model_of(r)
    fisheye = r.first(("fisheye_model",))  # the OpenCV calibration sample since 4.x
    if fisheye is not None and r.number(*fisheye):
        model = "fisheye"
    K: Any
    if "fx" in r.data:
        K = [
            [r.need("fx"), r.number("skew", r.data.get("skew", 0.0)), r.need("cx")],
            [0.0, r.need("fy"), r.need("cy")],
            [0.0, 0.0, 1.0],
        ]
    else:
        entry = r.first(_K_KEYS)
        if entry is None:
            raise r.fail(
                "camera_matrix",
                "expected a 3x3 camera matrix (or fx, fy, cx, cy), got none; keys found: "
                f"{', '.join(map(str, r.data)) or 'none'}.",
            )
        K = r.matrix(*entry)
        if K.size == 9:
            K = K.reshape(3, 3)
        if K.shape != (3, 3):
            raise r.fail(entry[0], f"expected a 3x3 matrix, got shape {K.shape}.")
    dist = _dist_of(r, model)
    width = r.first(_WIDTH_KEYS)
    height = r.first(_HEIGHT_KEYS)
    return (
        K,
        dist,
        None if width is None else r.size(*width),
        None if height is None else r.size(*height),
        model,
    )


def _kalibr(r: _Reader) -> CameraParts:
    """One camera of a Kalibr camchain: ``camera_model``, ``intrinsics [fu, fv, pu, pv]``,
    ``distortion_model`` radtan / equidistant / none, ``distortion_coeffs``, ``resolution``."""
    entry = r.first(("camera_model",))
    if entry is not None and str(entry[1]).lower() != "pinhole":
        raise r.fail(
            "camera_model",
            f"expected 'pinhole' (the model posekit projects with), got {entry[1]!r}.",
        )
    intrinsics = r.matrix("intrinsics", r.data["intrinsics"]).reshape(-1)
    if intrinsics.size != 4:
        raise r.fail("intrinsics", f"expected [fu, fv, pu, pv], got {intrinsics.size} numbers.")
    fu, fv, pu, pv = intrinsics.tolist()
    name = str(r.data.get("distortion_model", "none")).lower()
    r.used.add("distortion_model")
    if name not in ("radtan", "equidistant", "none"):
        raise r.fail(
            "distortion_model",
            f"expected radtan, equidistant or none, got {r.data['distortion_model']!r}.",
        )
    model = "fisheye" if name == "equidistant" else "pinhole"
    dist = np.zeros(0)
    if name != "none":
        dist = r.matrix("distortion_coeffs", r.data.get("distortion_coeffs", [])).reshape(-1)
        if dist.size != 4:
            raise r.fail(
                "distortion_coeffs", f"expected 4 coefficients for {name}, got {dist.size}."
            )
    width = height = None
    if "resolution" in r.data:
        size = r.matrix("resolution", r.data["resolution"]).reshape(-1)
        if size.size != 2:
            raise r.fail("resolution", f"expected [width, height], got {size.size} numbers.")
        width, height = r.size("resolution", size[0]), r.size("resolution", size[1])
    return [[fu, 0.0, pu], [0.0, fv, pv], [0.0, 0.0, 1.0]], dist, width, height, model


def _photonvision(r: _Reader) -> CameraParts:
    """PhotonVision's calibration JSON: ``cameraIntrinsics``, ``distCoeffs`` (older versions:
    ``cameraExtrinsics``, which held the distortion coefficients), ``resolution``."""
    entry = r.first(("lensmodel", "lensModel"))
    if entry is not None and not str(entry[1]).upper().startswith("LENSMODEL_OPENCV"):
        raise r.fail(entry[0], f"expected an OpenCV lens model, got {entry[1]!r}.")
    K = r.matrix("cameraIntrinsics", r.data["cameraIntrinsics"]).reshape(-1)
    if K.size != 9:
        raise r.fail("cameraIntrinsics", f"expected 9 numbers, got {K.size}.")
    found = r.first(("distCoeffs", "cameraExtrinsics"))
    dist = np.zeros(0) if found is None else r.matrix(*found).reshape(-1)
    if dist.size not in _PINHOLE_SIZES:
        raise r.fail(
            found[0] if found else "distCoeffs",
            f"expected 0, 4, 5, 8, 12 or 14 coefficients, got {dist.size}.",
        )
    width = height = None
    resolution = r.data.get("resolution")
    r.used.add("resolution")
    if isinstance(resolution, Mapping):
        sub = _Reader(resolution, r.file, "resolution.")
        width = sub.size("width", resolution.get("width"))
        height = sub.size("height", resolution.get("height"))
    return K.reshape(3, 3), dist, width, height, "pinhole"


#: ViSP's projection models, XML and JSON spellings.
_VISP_PLAIN = ("perspectiveprojwithoutdistortion", "perspectivewithoutdistortion")
_VISP_RADIAL = ("perspectiveprojwithdistortion", "perspectivewithdistortion")
_VISP_KB = ("projwithkannalabrandtdistortion", "kannalabrandtdistortion")


def _visp_model(r: _Reader, kind: str, width: int | None, height: int | None) -> CameraParts:
    """One ViSP model: ``u = u0 + px x (1 + kud r^2)`` is OpenCV's pinhole model with
    ``k1 = kud`` (``kdu`` is ViSP's fitted inverse, not needed); Kannala-Brandt with four
    coefficients is OpenCV's fisheye model."""
    K = [[r.need("px"), 0.0, r.need("u0")], [0.0, r.need("py"), r.need("v0")], [0.0, 0.0, 1.0]]
    if kind in _VISP_RADIAL:
        r.used.add("kdu")
        return K, [r.need("kud"), 0.0, 0.0, 0.0], width, height, "pinhole"
    if kind in _VISP_KB:
        keys = [k for k in ("k1", "k2", "k3", "k4", "k5") if k in r.data]
        values = (
            r.matrix("dist_coeffs", r.data["dist_coeffs"]).reshape(-1)
            if "dist_coeffs" in r.data
            else np.array([r.number(k, r.data[k]) for k in keys])
        )
        if values.size != 4:
            raise r.fail(
                "dist_coeffs", f"expected 4 Kannala-Brandt coefficients, got {values.size}."
            )
        return K, values, width, height, "fisheye"
    return K, [], width, height, "pinhole"


def _visp_json(r: _Reader) -> CameraParts:
    entry = r.first(("model",))
    kind = str(entry[1]).lower() if entry is not None else _VISP_PLAIN[0]
    if kind not in _VISP_PLAIN + _VISP_RADIAL + _VISP_KB:
        raise r.fail(
            "model", f"expected a ViSP projection model, got {entry[1] if entry else None!r}."
        )
    width = r.first(_WIDTH_KEYS)
    height = r.first(_HEIGHT_KEYS)
    return _visp_model(
        r,
        kind,
        None if width is None else r.size(*width),
        None if height is None else r.size(*height),
    )


def _visp_xml_camera(r: _Reader) -> CameraParts:
    """A ViSP ``<camera>``: its model with distortion when it has one, else without."""
    models = r.data.get("model")
    r.used.update({"model", "name"})
    models = list(models) if isinstance(models, _Many) else [models]
    by_kind: dict[str, Mapping[str, Any]] = {}
    for model in models:
        if isinstance(model, Mapping):
            by_kind[str(model.get("type", "")).lower()] = model
    for kind in _VISP_RADIAL + _VISP_KB + _VISP_PLAIN:
        if kind in by_kind:
            sub = _Reader(by_kind[kind], r.file, "model.")
            width = r.first(("image_width",))
            height = r.first(("image_height",))
            parts = _visp_model(
                sub,
                kind,
                None if width is None else r.size(*width),
                None if height is None else r.size(*height),
            )
            sub.used.add("type")
            sub.check_distortion_read()
            return parts
    raise r.fail("model", f"expected a ViSP projection model, got {sorted(by_kind) or 'none'}.")


#: Which reader a mapping is for, by the keys that tell its tool.
_READERS: tuple[
    tuple[Callable[[Mapping[str, Any]], bool], Callable[[_Reader], CameraParts]], ...
] = (
    (lambda d: "intrinsics" in d and ("camera_model" in d or "distortion_model" in d), _kalibr),
    (lambda d: "cameraIntrinsics" in d, _photonvision),
    (lambda d: {"px", "py", "u0", "v0"} <= set(d), _visp_json),
    (lambda d: isinstance(d.get("model"), (Mapping, _Many)) and "fx" not in d, _visp_xml_camera),
    (lambda d: True, _generic),
)


def _cameras_in(data: Mapping[str, Any]) -> dict[str, Mapping[str, Any]]:
    """Named cameras of a multi-camera file: Kalibr's ``cam0, cam1, ...``, ViSP's ``<camera>``
    elements by ``<name>``. Empty for a single-camera file."""
    kalibr = {
        str(k): v
        for k, v in data.items()
        if re.fullmatch(r"cam\d+", str(k)) and isinstance(v, Mapping) and "intrinsics" in v
    }
    if kalibr:
        return kalibr
    visp = data.get("camera")
    if visp is not None:
        cameras = list(visp) if isinstance(visp, _Many) else [visp]
        named: dict[str, Mapping[str, Any]] = {}
        for index, camera in enumerate(cameras):
            if isinstance(camera, Mapping):
                name = str(camera.get("name") or f"camera{index}")
                if name in named:  # one name at several sizes: tell them apart by size
                    name = f"{name}@{camera.get('image_width')}x{camera.get('image_height')}"
                named[name] = camera
        return named
    return {}


def read_camera(path: str | Path) -> CameraParts:
    """The parts of the camera in a file; ``path#NAME`` picks one of several cameras.

    Raises
    ------
    CameraFileError
        Naming the file, the key and what was expected.
    """
    text = str(path)
    name = None
    if "#" in text and not Path(text).is_file():
        text, name = text.rsplit("#", 1)
    file = Path(text)
    data = load_tree(file)
    if not isinstance(data, Mapping):
        raise CameraFileError(
            f"{file}: expected a mapping of calibration keys, got {type(data).__name__}."
        )
    cameras = _cameras_in(data)
    where = ""
    if name is not None:
        if name not in cameras:
            listed = ", ".join(cameras) or "none (a single-camera file)"
            raise CameraFileError(f"{file}: expected a camera named {name!r}; cameras: {listed}.")
        data, where = cameras[name], f"{name}."
    elif len(cameras) > 1:
        raise CameraFileError(
            f"{file}: holds {len(cameras)} cameras ({', '.join(cameras)}); pick one with "
            f"{file}#NAME."
        )
    elif cameras:
        ((where, data),) = ((f"{k}.", v) for k, v in cameras.items())
    reader = _Reader(data, file, where)
    parts = next(read for matches, read in _READERS if matches(data))(reader)
    reader.check_distortion_read()
    return parts
