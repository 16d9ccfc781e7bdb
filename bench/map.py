"""``posekit map`` on rendered rooms against their truth, and against its own initialisation.

Run: ``.venv/bin/python bench/map.py [--views 500] [--coverage-renders 16] [--coverage-views 200]
[--locate-views 120] [--workers 2]``

1. **Accuracy and time.** A room of 32 tags (data_synth/room.py; 0.16 m wall tags at 1-4 m,
   ``standard`` noise), a walk of ``--views`` views, mapped with ``posekit.batch.map_files``
   (detection on ``--workers`` processes included in the time). Errors relative to an origin
   tag, as the median over the choice of origin among the 0.16 m tags, for the map and for
   its initialisation (single-tag poses chained along the graph), side by side. Targets:
   position <= 1 mm RMS, rotation <= 0.05 deg RMS, map >= 5x better in position than the
   initialisation, 500 views in <= 60 s on 2 cores. The same map again with
   ``--solver least_squares`` (scipy's), its time against the default's and the largest
   difference between the two maps.
2. **Honest sigmas.** ``--coverage-renders`` noise renders of one ``--coverage-views`` walk,
   each mapped. The share of tag position errors (relative to the map's origin) within
   2 sigma per axis, pooled. Target 0.90-0.99. Errors relative to the origin share its own
   orientation error, so one render's coverage is nearly one draw; hence 16 renders, and the
   range per render and after a best rigid fit are printed too.
3. **Locating with the map.** A second walk through the same room: each view's camera located
   with the mapped layout (after a best rigid fit of the mapped tag centres to the true ones)
   and with the true layout. Camera position errors compared. Target: mapped <= 1.5x true.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from data_synth.dataset import read_walk, write_room
from data_synth.map_eval import compare_layouts
from posekit.batch import DetectorConfig, map_files
from posekit.camera import Camera
from posekit.detect import Detector
from posekit.layout import Layout, LayoutTag
from posekit.locate import locate_camera
from posekit.transform import Transform

ORIGIN = ("tag36h11", 0)
FAMILIES = ("tag36h11", "tag25h9")


def config_for(folder: Path) -> DetectorConfig:
    truth = Layout.from_file(folder / "truth_layout.yaml")
    return DetectorConfig(
        families=FAMILIES,
        camera=Camera.from_file(folder / "camera.yaml"),
        tag_sizes={tag.key: tag.size for tag in truth},
    )


def mapped(folder: Path, workers: int, out: Path, solver: str = "lm") -> tuple[object, float]:
    start = time.perf_counter()
    solution, summary = map_files(
        inputs=[folder / "images"],
        config=config_for(folder),
        out=out,
        origin=ORIGIN,
        workers=workers,
        force=True,
        quiet=True,
        solver=solver,
    )
    assert not summary.failures, summary.failures[:3]
    return solution, time.perf_counter() - start


def fit_rigid(source: np.ndarray, target: np.ndarray) -> Transform:
    """The rotation and translation that best map ``source`` points onto ``target`` (Kabsch)."""
    cs, ct = source.mean(0), target.mean(0)
    U, _, Vt = np.linalg.svd((source - cs).T @ (target - ct))
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    return Transform(R, ct - R @ cs)


def accuracy(views: int, workers: int, scratch: Path) -> Layout:
    folder = scratch / "room"
    start = time.perf_counter()
    write_room(out=folder, views=views, seed=1)
    print(f"rendered {views} views in {time.perf_counter() - start:.0f} s")
    solution, seconds = mapped(folder, workers, scratch / "map.yaml")
    truth = Layout.from_file(folder / "truth_layout.yaml")
    rows = []
    for name, layout in (("map", solution.layout), ("initialisation", solution.initial)):  # type: ignore[attr-defined]
        _own, per_origin = compare_layouts(layout, truth)
        position = float(np.median([e.position_rms_m for e in per_origin]))
        rotation = float(np.median([e.rotation_rms_deg for e in per_origin]))
        rows.append((name, position, rotation, len(per_origin)))
    print(f"{views} views, {len(solution.layout)} tags mapped in {seconds:.1f} s with "  # type: ignore[attr-defined]
          f"{workers} workers, detection included (target <= 60 s for 500)")  # fmt: skip
    for name, position, rotation, count in rows:
        print(
            f"  {name:15s} position RMS {1000 * position:7.3f} mm   rotation RMS "
            f"{rotation:7.4f} deg   (median over {count} origins of 0.16 m)"
        )
    (_, p_map, r_map, _), (_, p_init, r_init, _) = rows
    print(
        f"map vs initialisation: position {p_init / p_map:.1f}x better (target >= 5), "
        f"rotation {r_init / r_map:.1f}x better; targets position <= 1 mm, rotation <= 0.05 deg"
    )
    other, other_s = mapped(folder, workers, scratch / "map_ls.yaml", solver="least_squares")
    gap = max(
        float(np.abs(tag.tag2world.t - other.layout[tag.key].tag2world.t).max())  # type: ignore[attr-defined]
        for tag in solution.layout  # type: ignore[attr-defined]
    )
    print(
        f"--solver least_squares: {other_s:.1f} s, {other_s / seconds:.2f}x the time of lm "
        f"(detection included in both); tag positions differ by {1e6 * gap:.3f} um at most"
    )
    return solution.layout  # type: ignore[attr-defined,no-any-return]


def coverage(renders: int, views: int, workers: int, scratch: Path) -> None:
    inside, total, chi2, each, rigid = 0.0, 0, [], [], []
    for k in range(renders):
        folder = scratch / f"noise{k}"
        write_room(out=folder, views=views, seed=1, noise_seed=100 + k)
        solution, _ = mapped(folder, workers, scratch / f"noise{k}.yaml")
        truth = Layout.from_file(folder / "truth_layout.yaml")
        own, _ = compare_layouts(solution.layout, truth)  # type: ignore[attr-defined]
        assert own is not None
        count = 3 * len(own.position_m)
        inside += own.coverage * count
        total += count
        each.append(own.coverage)
        rigid.append(_rigid_coverage(solution.layout, truth))  # type: ignore[attr-defined]
        chi2.append(solution.chi2_dof)  # type: ignore[attr-defined]
    print(
        f"per-axis 2-sigma coverage of tag positions, {renders} noise renders of {views} views: "
        f"{inside / total:.3f} over {total} axes (target 0.90-0.99); per render "
        f"{min(each):.3f}-{max(each):.3f}; after a best rigid fit of the centres (the origin's "
        f"own error taken out) {min(rigid):.3f}-{max(rigid):.3f}; chi-square per degree of "
        f"freedom {np.min(chi2):.2f}-{np.max(chi2):.2f}"
    )


def _rigid_coverage(mapped: Layout, truth: Layout) -> float:
    """The 2-sigma coverage of the centres relative to the map's origin after the best rigid
    fit of the mapped centres to the true ones: what is left once the error every tag shares
    (the origin's own orientation error times each tag's distance) is taken out."""
    origin = truth[ORIGIN].tag2world.inv()
    tags = [t for t in mapped if t.key != ORIGIN and t.key in truth and t.covariance is not None]
    centres = np.array([t.tag2world.t for t in tags])
    true = np.array([(origin * truth[t.key].tag2world).t for t in tags])
    sigma = np.array([np.sqrt(np.diag(t.covariance)[3:]) for t in tags if t.covariance is not None])
    fit = fit_rigid(centres, true)
    return float(np.mean(np.abs(fit.apply(centres) - true) <= 2.0 * sigma))


def locate(layout: Layout, views: int, scratch: Path) -> None:
    folder = scratch / "walk2"
    write_room(out=folder, views=views, seed=1, walk_seed=2)
    truth = Layout.from_file(folder / "truth_layout.yaml")
    keys = [tag.key for tag in layout if tag.key in truth]
    fit = fit_rigid(
        np.array([layout[k].tag2world.t for k in keys]),
        np.array([truth[k].tag2world.t for k in keys]),
    )
    aligned = Layout(
        {k: LayoutTag(k[0], k[1], layout[k].size, fit * layout[k].tag2world) for k in keys}
    )
    config = config_for(folder)
    detector = Detector(FAMILIES, camera=config.camera, tag_sizes=config.tag_sizes)
    errors: dict[str, list[float]] = {"mapped": [], "true": []}
    for name, cam2world in read_walk(folder):
        detections = detector.detect(cv2.imread(str(folder / name), cv2.IMREAD_GRAYSCALE))
        if not any((d.family, d.id) in aligned for d in detections):
            continue
        assert config.camera is not None
        for label, lay in (("mapped", aligned), ("true", truth)):
            located = locate_camera(detections, config.camera, lay)
            errors[label].append(float(np.linalg.norm(located.cam2world.t - cam2world.t)))
    rms = {k: float(np.sqrt(np.mean(np.square(v)))) for k, v in errors.items()}
    print(
        f"second walk, {len(errors['true'])} views located: camera position RMS "
        f"{1000 * rms['mapped']:.2f} mm with the mapped layout, {1000 * rms['true']:.2f} mm "
        f"with the true one: {rms['mapped'] / rms['true']:.2f}x (target <= 1.5)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, default=500)
    parser.add_argument("--coverage-renders", type=int, default=16)
    parser.add_argument("--coverage-views", type=int, default=200)
    parser.add_argument("--locate-views", type=int, default=120)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        scratch = Path(tmp)
        layout = accuracy(args.views, args.workers, scratch)
        locate(layout, args.locate_views, scratch)
        if args.coverage_renders:
            coverage(args.coverage_renders, args.coverage_views, args.workers, scratch)


if __name__ == "__main__":
    main()
