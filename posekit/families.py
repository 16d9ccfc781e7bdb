"""Marker families: one table with each family's layout and how each backend names it.

The table replaces any ``if family == ...`` chain: a backend looks its family up here.
What ``tag_size`` means per family is written in ``docs/conventions.md``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from posekit.errors import InvalidInputError, PosekitError

__all__ = ["FAMILIES", "Family", "get_family", "opencv_dictionary", "printed_cells"]

#: Suffixes of the files ``Family.from_dictionary_file`` reads (OpenCV's FileStorage formats).
DICTIONARY_SUFFIXES = (".yml", ".yaml", ".json", ".xml")


@dataclass(frozen=True)
class Family:
    """A marker family.

    Attributes
    ----------
    name : str
        posekit's name: the AprilTag name (``tag36h11``) or OpenCV's (``DICT_4X4_50``).
    apriltag : str or None
        The AprilTag library's name, if that library decodes the family.
    opencv : int or None
        The ``cv2.aruco`` predefined dictionary, if OpenCV decodes the family.
    width_at_border : int
        Cells across the square spanned by the detection corners. ``tag_size`` is the side of
        that square (the black square's side for tag36h11 and ArUco markers).
    total_width : int
        Cells across the printed tag including its quiet (white) border.
    reversed_border : bool
        AprilTag 3 layouts whose detection square has a white border inside a black one.
    opencv_turns : int
        Quarter turns (counter-clockwise as seen) that take OpenCV's marker image to the
        family's upright image; 2 for OpenCV's AprilTag dictionaries.
    max_hamming : int
        The apriltag backend's default for the bit errors it corrects: the C library's 2 where
        the family's minimum distance keeps noise out, less for weak families.
    min_margin : float
        The apriltag backend's default floor on the decision margin (ghost tags decode with
        small margins). ``docs/conventions.md`` gives the measurements behind both.
    dictionary : tuple of (bytes, int) or None
        A custom OpenCV dictionary carried by the family itself (:meth:`from_dictionary_file`):
        its ``bytesList`` as bytes and its ``maxCorrectionBits``. Carried, not registered, so
        that a family travels with the detector's configuration into worker processes.
    """

    name: str
    apriltag: str | None
    opencv: int | None
    width_at_border: int
    total_width: int
    reversed_border: bool = False
    opencv_turns: int = 0
    max_hamming: int = 2
    min_margin: float = 0.0
    dictionary: tuple[bytes, int] | None = None

    @classmethod
    def from_dictionary_file(cls, path: str | Path, name: str | None = None) -> Family:
        """A custom ArUco dictionary from a file OpenCV writes (``Dictionary.writeDictionary``,
        the tutorials' ``tutorial_dict.yml``: ``nmarkers``, ``markersize``, ``marker_<i>``
        bit strings, optional ``maxCorrectionBits``), read by OpenCV's own
        ``Dictionary.readDictionary``. The family is named ``name`` or the file's stem; its
        ids are the marker indices. Pass it wherever a family name goes
        (``Detector(families=[family])``); nothing is registered globally.

        Parameters
        ----------
        path : str or Path
            The dictionary file (YAML, JSON or XML, as ``cv2.FileStorage`` writes them).
        name : str, optional
            The family's name; by default the file's stem.

        Returns
        -------
        Family
            With ``dictionary`` set and ``width_at_border`` = ``markersize`` + 2.

        Raises
        ------
        InvalidInputError
            If the file does not exist.
        PosekitError
            If it is not an OpenCV dictionary; the message names the file.
        """
        file = Path(path)
        if not file.is_file():
            raise InvalidInputError(f"{file}: no such dictionary file.")
        try:
            storage = cv2.FileStorage(str(file), cv2.FILE_STORAGE_READ)
        except (cv2.error, SystemError) as exc:  # SystemError: FileStorage's parsers raising
            raise PosekitError(f"{file}: not a readable OpenCV dictionary file.") from exc
        try:
            if not storage.isOpened():
                raise PosekitError(f"{file}: not a readable OpenCV dictionary file.")
            node = storage.getNode("nmarkers")
            count = -1 if node.empty() else int(node.real())
            dictionary = cv2.aruco.Dictionary()
            if count < 0 or not dictionary.readDictionary(storage.root()):
                raise PosekitError(
                    f"{file}: expected an OpenCV dictionary (keys nmarkers, markersize, "
                    "marker_0, ...), got none."
                )
        except (cv2.error, SystemError) as exc:
            raise PosekitError(f"{file}: not a valid OpenCV dictionary.") from exc
        finally:
            storage.release()
        size = int(dictionary.markerSize)
        markers = np.asarray(dictionary.bytesList, dtype=np.uint8)
        if size <= 0 or markers.ndim != 3 or len(markers) != count or count == 0:
            raise PosekitError(
                f"{file}: expected nmarkers = {count} markers of markersize bits, "
                f"got {0 if markers.ndim != 3 else len(markers)} of size {size}."
            )
        return cls(
            name or file.stem,
            None,
            None,
            size + 2,
            size + 4,
            dictionary=(markers.tobytes(), int(dictionary.maxCorrectionBits)),
        )

    @property
    def data_bits(self) -> int:
        """Cells across the data area inside a one-cell border (the marker size in OpenCV)."""
        return self.width_at_border - 2

    def cell_size(self, tag_size: float) -> float:
        """Side of one cell in metres for a tag whose detection square is ``tag_size``.

        Parameters
        ----------
        tag_size : float
            Side of the detection square, metres.

        Returns
        -------
        float
        """
        return tag_size / self.width_at_border


def _aruco(name: str, bits: int) -> Family:
    return Family(name, None, int(getattr(cv2.aruco, name)), bits + 2, bits + 4)


def _apriltag(
    name: str,
    opencv_name: str | None,
    bits_at_border: int,
    total: int,
    max_hamming: int = 2,
    min_margin: float = 0.0,
) -> Family:
    opencv = None if opencv_name is None else int(getattr(cv2.aruco, opencv_name))
    reversed_border = total - bits_at_border > 2
    return Family(
        name, name, opencv, bits_at_border, total, reversed_border, 2, max_hamming, min_margin
    )


FAMILIES: dict[str, Family] = {
    f.name: f
    for f in (
        _apriltag("tag36h11", "DICT_APRILTAG_36h11", 8, 10),
        _apriltag("tag36h10", "DICT_APRILTAG_36h10", 8, 10),
        # Weak families: see docs/conventions.md, "Ghost tags", for the measurements.
        _apriltag("tag25h9", "DICT_APRILTAG_25h9", 7, 9, max_hamming=1, min_margin=5.0),
        _apriltag("tag16h5", "DICT_APRILTAG_16h5", 6, 8, max_hamming=0, min_margin=25.0),
        _apriltag("tagCircle21h7", None, 5, 9, max_hamming=0),
        _apriltag("tagCircle49h12", None, 5, 11),
        _apriltag("tagStandard41h12", None, 5, 9),
        _apriltag("tagStandard52h13", None, 6, 10),
        _apriltag("tagCustom48h12", None, 6, 10),
        *(
            _aruco(f"DICT_{n}X{n}_{count}", n)
            for n in (4, 5, 6, 7)
            for count in (50, 100, 250, 1000)
        ),
        _aruco("DICT_ARUCO_ORIGINAL", 5),
        _aruco("DICT_ARUCO_MIP_36h12", 6),
    )
}

#: Other spellings users type, e.g. OpenCV's names of the AprilTag families.
_ALIASES = {
    "DICT_APRILTAG_36H11": "tag36h11",
    "DICT_APRILTAG_36H10": "tag36h10",
    "DICT_APRILTAG_25H9": "tag25h9",
    "DICT_APRILTAG_16H5": "tag16h5",
    "DICT_ARUCO_MIP_36H12": "DICT_ARUCO_MIP_36h12",
}
_BY_LOWER = {name.lower(): name for name in FAMILIES} | {
    alias.lower(): name for alias, name in _ALIASES.items()
}


def get_family(name: str | Family) -> Family:
    """Look a family up by posekit's name or a common alias (case-insensitive); a
    :class:`Family` (such as a custom dictionary's) is returned as it is.

    Parameters
    ----------
    name : str or Family

    Returns
    -------
    Family

    Raises
    ------
    InvalidInputError
        For a name posekit does not know; the message lists the known ones.
    """
    if isinstance(name, Family):
        return name
    key = _BY_LOWER.get(str(name).lower())
    if key is None:
        raise InvalidInputError(
            f"Expected family to be one of {', '.join(FAMILIES)}, got {name!r}."
        )
    return FAMILIES[key]


def opencv_dictionary(family: Family) -> Any:
    """The ``cv2.aruco.Dictionary`` of a family OpenCV decodes."""
    if family.dictionary is not None:
        data, correction = family.dictionary
        size = family.data_bits
        markers = np.frombuffer(data, dtype=np.uint8).reshape(-1, (size * size + 7) // 8, 4)
        return cv2.aruco.Dictionary(markers, size, correction)
    if family.opencv is None:
        raise InvalidInputError(
            f"Expected a family OpenCV decodes, got {family.name!r}; use backend='apriltag'."
        )
    return cv2.aruco.getPredefinedDictionary(family.opencv)


def printed_cells(family: str | Family, marker_id: int) -> npt.NDArray[np.bool_] | None:
    """The tag as printed upright, one value per cell (True = white), its quiet zone included:
    ``(total_width, total_width)``, the first row the top one (posekit's corner 0 is its
    top-left). None for the families whose images OpenCV does not draw (the AprilTag 3
    layouts with a reversed border, tagCircle and tagStandard).

    Parameters
    ----------
    family : str or Family
    marker_id : int

    Returns
    -------
    ndarray of bool or None
    """
    resolved = get_family(family)
    if resolved.reversed_border or (resolved.opencv is None and resolved.dictionary is None):
        return None
    n = resolved.total_width
    packed = np.frombuffer(_printed_cells_packed(resolved, int(marker_id)), dtype=np.uint8)
    cells: npt.NDArray[np.bool_] = np.unpackbits(packed)[: n * n].reshape(n, n).astype(bool)
    return cells


@lru_cache(maxsize=4096)
def _printed_cells_packed(family: Family, marker_id: int) -> bytes:
    dictionary = opencv_dictionary(family)
    if not 0 <= marker_id < len(dictionary.bytesList):
        raise InvalidInputError(
            f"Expected an id of {family.name} in 0..{len(dictionary.bytesList) - 1}, "
            f"got {marker_id}."
        )
    side = family.width_at_border
    image = cv2.aruco.generateImageMarker(dictionary, marker_id, side, borderBits=1)
    upright = np.rot90(image, k=family.opencv_turns)  # OpenCV's image -> the upright tag
    pad = (family.total_width - family.width_at_border) // 2
    cells = np.pad(upright > 127, pad, constant_values=True)
    return bytes(np.packbits(cells.reshape(-1)))
