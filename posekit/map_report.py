"""``posekit map --report``: per-tag sightings, sigma and residuals, and a drawing of the map."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from posekit.errors import OutputError
from posekit.mapping import MapSolution

__all__ = ["report_rows", "write_report"]

#: A tag whose position sigma is this many times the map's median is marked as poorly
#: constrained in the table.
POOR_FACTOR = 3.0


def report_rows(solution: MapSolution) -> list[dict[str, object]]:
    """One row per mapped tag: its centre, sightings, sigmas and corner residual.

    Parameters
    ----------
    solution : MapSolution

    Returns
    -------
    list of dict
        Keys ``tag``, ``size``, ``x``, ``y``, ``z``, ``sightings``, ``position_sigma_mm``
        (the largest of the three axes), ``rotation_sigma_deg`` (likewise), ``residual_px``,
        ``poor`` (position sigma over :data:`POOR_FACTOR` times the median).
    """
    rows: list[dict[str, object]] = []
    sigmas: list[float] = []
    for tag in solution.layout:
        rotation, position = solution.sigma(tag.key)
        x, y, z = tag.tag2world.t
        sigmas.append(round(1000.0 * float(position.max()), 3))
        rows.append(
            {
                "tag": f"{tag.family}:{tag.id}",
                "size": tag.size,
                "x": round(float(x), 4),
                "y": round(float(y), 4),
                "z": round(float(z), 4),
                "sightings": solution.sightings.get(tag.key, 0),
                "position_sigma_mm": sigmas[-1],
                "rotation_sigma_deg": round(float(rotation.max()), 4),
                "residual_px": round(solution.residual_px.get(tag.key, float("nan")), 4),
            }
        )
    positive = [sigma for sigma in sigmas if sigma > 0]
    median = float(np.median(positive)) if positive else 0.0
    for row, sigma in zip(rows, sigmas, strict=True):
        row["poor"] = median > 0 and sigma > POOR_FACTOR * median
    return rows


def write_report(solution: MapSolution, folder: Path) -> str:
    """Write ``folder/tags.csv`` and ``folder/map.png`` (when matplotlib is installed, the
    ``posekit[plot]`` extra); return the table as text.

    Parameters
    ----------
    solution : MapSolution
    folder : Path

    Returns
    -------
    str
        The per-tag table, a line per tag, poorly constrained ones marked.
    """
    rows = report_rows(solution)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with (folder / "tags.csv").open("w", encoding="utf-8", newline="") as stream:
            writer = csv.DictWriter(stream, fieldnames=list(rows[0]) if rows else ["tag"])
            writer.writeheader()
            writer.writerows(rows)
    except OSError as exc:
        raise OutputError(f"{folder}: cannot write the report: {exc.strerror or exc}.") from exc
    lines = [
        f"{'tag':16s} {'size':>6s} {'seen':>5s} {'sigma mm':>9s} {'sigma deg':>9s} {'resid px':>8s}"
    ]
    for row in rows:
        mark = "  poorly constrained" if row["poor"] else ""
        lines.append(
            f"{row['tag']!s:16s} {row['size']:6.3f} {row['sightings']!s:>5s} "
            f"{row['position_sigma_mm']:9.3f} {row['rotation_sigma_deg']:9.4f} "
            f"{row['residual_px']:8.4f}{mark}"
        )
    lines.append(f"chi-square per degree of freedom: {solution.chi2_dof:.2f}")
    for group in solution.groups:
        lines.append("not connected, not mapped: " + ", ".join(f"{f}:{i}" for f, i in group))
    _plot(solution, folder / "map.png")
    return "\n".join(lines)


def _plot(solution: MapSolution, target: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    figure, axes = plt.subplots(1, 2, figsize=(12, 5.5))
    centres = np.array([tag.tag2world.t for tag in solution.layout])
    # Draw in the tags' principal axes: the plan (the two widest spreads) and an elevation,
    # whatever the origin tag's own axes are.
    _, _, basis = np.linalg.svd(centres - centres.mean(0))
    path = np.array([c.t for _, c in sorted(solution.cam2world.items())]).reshape(-1, 3)
    views = (((0, 1), "plan (principal axes 1, 2)"), ((0, 2), "elevation (principal axes 1, 3)"))
    families = [tag.family for tag in solution.layout]
    common = max(set(families), key=families.count)
    for ax, ((i, j), title) in zip(axes, views, strict=True):
        u, v = basis[i], basis[j]
        if len(path):
            ax.plot(path @ u, path @ v, ".-", color="0.6", markersize=2, lw=0.5, label="camera")
        for tag in solution.layout:
            R, t = tag.tag2world.R, tag.tag2world.t
            half = tag.size / 2.0
            ends = np.array([t - half * R[:, 0], t + half * R[:, 0]])
            ax.plot(ends @ u, ends @ v, "-", color="tab:blue", lw=2)
            normal = np.array([t, t + 2.0 * half * R[:, 2]])
            ax.plot(normal @ u, normal @ v, "-", color="tab:red", lw=0.8)
            label = f"{tag.id}" if tag.family == common else f"{tag.family}:{tag.id}"
            ax.annotate(label, (t @ u, t @ v), fontsize=7)
        ax.set_title(title)
        ax.set_aspect("equal")
        ax.set_xlabel("m")
        ax.set_ylabel("m")
    axes[0].legend(loc="best", fontsize=8)
    figure.suptitle("posekit map: tags (blue, red: face normal) and the camera path")
    figure.tight_layout()
    figure.savefig(target, dpi=110)
    plt.close(figure)
