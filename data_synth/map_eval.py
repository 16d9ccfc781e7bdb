"""A mapped layout against a room's true one: tag errors relative to an origin tag.

The error of a tag relative to the origin is the difference between its mapped and true
poses in the origin's frame. It is mostly the origin's own orientation error times the lever
arm, so one origin alone is a noisy yardstick: :func:`compare_layouts` also gives the median
over a set of origins. With the map's own origin (the tag the map fixed), the tags'
covariances apply, and the share of position errors within 2 sigma per axis says whether
they are honest.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from posekit.errors import InvalidInputError
from posekit.layout import Layout, TagKey
from posekit.transform import Transform

__all__ = ["LayoutErrors", "compare_layouts", "map_origin", "relative_errors"]


@dataclass(frozen=True)
class LayoutErrors:
    """Errors of a mapped layout against the truth, relative to one origin tag.

    Attributes
    ----------
    origin : (family, id)
    position_m : dict
        Each other common tag's position error (metres), in the origin's frame.
    rotation_deg : dict
        Each other common tag's rotation error (degrees).
    coverage : float
        Share of position errors within 2 sigma per axis (NaN where the layout has no
        covariances, or ``origin`` is not the tag the map fixed).
    """

    origin: TagKey
    position_m: dict[TagKey, float]
    rotation_deg: dict[TagKey, float]
    coverage: float = float("nan")

    @property
    def position_rms_m(self) -> float:
        return float(np.sqrt(np.mean(np.square(list(self.position_m.values())))))

    @property
    def rotation_rms_deg(self) -> float:
        return float(np.sqrt(np.mean(np.square(list(self.rotation_deg.values())))))


def map_origin(layout: Layout) -> TagKey | None:
    """The tag a map fixed as its world frame: the one at the identity pose, if any."""
    for tag in layout:
        if np.allclose(tag.tag2world.R, np.eye(3), atol=1e-12) and np.allclose(
            tag.tag2world.t, 0.0, atol=1e-12
        ):
            return tag.key
    return None


def relative_errors(mapped: Layout, truth: Layout, origin: TagKey) -> LayoutErrors:
    """Each common tag's error relative to ``origin``, aligned on it.

    Parameters
    ----------
    mapped, truth : Layout
    origin : (family, id)
        A tag of both layouts.

    Returns
    -------
    LayoutErrors
    """
    if origin not in mapped or origin not in truth:
        raise InvalidInputError(
            f"Expected the origin {origin[0]}:{origin[1]} in both layouts, got it in "
            f"{'neither' if origin not in mapped and origin not in truth else 'one'}."
        )
    o_map, o_true = mapped[origin].tag2world.inv(), truth[origin].tag2world.inv()
    fixed = map_origin(mapped) == origin
    position, rotation, inside = {}, {}, []
    for tag in mapped:
        if tag.key == origin or tag.key not in truth:
            continue
        rel_map: Transform = o_map * tag.tag2world
        rel_true: Transform = o_true * truth[tag.key].tag2world
        error = rel_map.t - rel_true.t
        position[tag.key] = float(np.linalg.norm(error))
        turn = Rotation.from_matrix(rel_map.R.T @ rel_true.R).magnitude()
        rotation[tag.key] = float(np.degrees(turn))
        if fixed and tag.covariance is not None:
            sigma = np.sqrt(np.clip(np.diag(tag.covariance)[3:], 0.0, None))
            inside += list(np.abs(error) <= 2.0 * sigma)
    coverage = float(np.mean(inside)) if inside else float("nan")
    return LayoutErrors(origin, position, rotation, coverage)


def compare_layouts(
    mapped: Layout, truth: Layout, origins: Sequence[TagKey] | None = None
) -> tuple[LayoutErrors | None, list[LayoutErrors]]:
    """Errors relative to the map's own origin, and relative to each of ``origins``.

    Parameters
    ----------
    mapped, truth : Layout
    origins : sequence of (family, id), optional
        Default: every common tag of the most common size (the room's wall tags).

    Returns
    -------
    (LayoutErrors or None, list of LayoutErrors)
        The first is None when the map has no tag at the identity pose.
    """
    common = [tag for tag in mapped if tag.key in truth]
    if len(common) < 2:
        raise InvalidInputError(
            f"Expected at least two tags in both layouts, got {len(common)} in common."
        )
    if origins is None:
        sizes = [round(truth[tag.key].size, 6) for tag in common]
        usual = max(set(sizes), key=sizes.count)
        origins = [tag.key for tag, size in zip(common, sizes, strict=True) if size == usual]
    own = map_origin(mapped)
    first = relative_errors(mapped, truth, own) if own is not None and own in truth else None
    return first, [relative_errors(mapped, truth, origin) for origin in origins]
