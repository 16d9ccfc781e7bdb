"""Tag layouts: where tags sit in a world frame, read from YAML or JSON (``docs/layouts.md``).

A tag's pose is ``tag2world``. Its orientation may be written the posekit way, as the world
coordinates of the tag's centre, a *nose* point (towards the printed right, the tag's +x) and a
*side* point (towards the printed top, +y): what a person can measure with a tape. Or as a
quaternion, or as a,b,d,f,g,h.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from posekit.errors import InvalidInputError, PosekitError
from posekit.families import get_family
from posekit.orientation import Orientation
from posekit.pose import tag_object_points
from posekit.transform import Transform
from posekit.validation import FloatArray

__all__ = ["Layout", "LayoutError", "LayoutTag"]

TagKey = tuple[str, int]


class LayoutError(PosekitError, ValueError):
    """A layout file or mapping that cannot be used; the message names the file and tag."""


@dataclass(frozen=True, eq=False)
class LayoutTag:
    """One tag of a layout: family, id, size (metres, ``docs/conventions.md``), ``tag2world``."""

    family: str
    id: int
    size: float
    tag2world: Transform

    @property
    def key(self) -> TagKey:
        return (self.family, self.id)

    def corners_world(self) -> FloatArray:
        """The detection corners in world coordinates, posekit's corner order, (4, 3)."""
        return self.tag2world.apply(tag_object_points(self.size))


@dataclass(frozen=True, eq=False)
class Layout:
    """Tags with known poses in one world frame."""

    tags: Mapping[TagKey, LayoutTag]
    source: str = "<layout>"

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
        """Read a layout from YAML (``.yaml``/``.yml``) or JSON (``.json``)."""
        file = Path(path)
        if not file.is_file():
            raise LayoutError(f"{file}: no such layout file.")
        text = file.read_text(encoding="utf-8")
        try:
            data = json.loads(text) if file.suffix.lower() == ".json" else yaml.safe_load(text)
        except (json.JSONDecodeError, yaml.YAMLError) as exc:
            raise LayoutError(
                f"{file}: not valid {file.suffix.lstrip('.').upper()}: {exc}"
            ) from exc
        return cls.from_dict(data, source=str(file))

    @classmethod
    def from_dict(cls, data: Any, *, source: str = "<layout>") -> Layout:
        """From a mapping ``{"family": ..., "size": ..., "tags": [{"id", ...}, ...]}``.

        ``family`` and ``size`` at the top are defaults for the tags. Each tag gives ``center``
        and one of: ``nose`` and ``side`` (world points), ``quat_xyzw``, ``abdfgh``.
        """
        if not isinstance(data, Mapping) or not isinstance(data.get("tags"), list):
            raise LayoutError(f"{source}: expected a mapping with a list under 'tags'.")
        tags: dict[TagKey, LayoutTag] = {}
        for index, entry in enumerate(data["tags"]):
            tag = _read_tag(entry, data, f"{source}: tags[{index}]")
            if tag.key in tags:
                raise LayoutError(
                    f"{source}: tags[{index}]: duplicate tag {tag.family} id {tag.id}."
                )
            tags[tag.key] = tag
        if not tags:
            raise LayoutError(f"{source}: expected at least one tag, got none.")
        return cls(tags, source)

    def as_dict(self) -> dict[str, Any]:
        """The layout as a mapping that :meth:`from_dict` reads back (centre, nose, side)."""
        out = []
        for tag in self:
            R, t = tag.tag2world.R, tag.tag2world.t
            half = tag.size / 2.0
            out.append(
                {
                    "family": tag.family,
                    "id": tag.id,
                    "size": tag.size,
                    "center": t.tolist(),
                    "nose": (t + half * R[:, 0]).tolist(),
                    "side": (t + half * R[:, 1]).tolist(),
                }
            )
        return {"tags": out}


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
    return LayoutTag(family, marker, size, Transform(orientation.as_matrix(), center))
