"""``posekit eval``: run the pipeline on a synthetic folder and report against its truth."""

from __future__ import annotations

import itertools
import json
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from data_synth.dataset import read_truth
from data_synth.evaluate import (
    Match,
    Summary,
    default_backend,
    detector_for,
    match_detections,
    sequence_jitter,
    summarize,
)
from posekit.camera import Camera
from posekit.detection import Detection
from posekit.errors import PosekitError
from posekit.image import load_image
from posekit.track import LAG_S, track_sequence

__all__ = ["DISTANCE_BINS", "TILT_BINS", "EvalReport", "evaluate_dataset", "format_report"]

DISTANCE_BINS = (0.0, 1.0, 2.0, 3.5, 6.0, 100.0)
TILT_BINS = (0.0, 20.0, 40.0, 60.0, 90.0)


@dataclass
class EvalReport:
    """Summaries per backend: overall, per preset, per distance and per tilt bin."""

    folder: str
    backends: dict[str, dict[str, Any]] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {"folder": self.folder, "backends": self.backends}


def _bins(matches: list[Match], key: str, edges: Sequence[float]) -> dict[str, Summary]:
    out = {}
    for lo, hi in itertools.pairwise(edges):
        chosen = [m for m in matches if lo <= getattr(m, key) < hi]
        if chosen:
            out[f"{lo:g}-{hi:g}"] = summarize(chosen)
    return out


def evaluate_dataset(
    *,
    folder: str | Path,
    backends: Sequence[str] | None = None,
    report_dir: str | Path | None = None,
) -> EvalReport:
    """Detect in every image of a ``posekit synth`` folder and compare with ``truth.jsonl``.

    ``backends`` defaults to ``apriltag``, or ``aruco`` when a family of the truth is one the
    AprilTag library does not decode (OpenCV's ArUco dictionaries).
    """
    root = Path(folder)
    truth = read_truth(root)
    all_truths = [t for entry in truth for t in entry.tags]
    if not backends:
        backends = (default_backend(all_truths),)
    camera_file = root / "camera.yaml"
    if not camera_file.is_file():
        raise PosekitError(f"{camera_file}: no such file; is {root} a posekit synth folder?")
    camera = Camera.from_file(camera_file)
    report = EvalReport(str(root))
    images = [(entry, load_image(root / entry.image)) for entry in truth]
    for backend in backends:
        detector = detector_for(all_truths, camera, backend)
        matches: list[Match] = []
        false_positives = 0
        per_preset: dict[str, list[Match]] = {}
        preset_fps: dict[str, int] = {}
        start = time.perf_counter()
        outputs = [detector.detect(image) for _entry, image in images]
        seconds = time.perf_counter() - start
        for (entry, _image), detections in zip(images, outputs, strict=True):
            found, fps = match_detections(detections, list(entry.tags))
            matches.extend(found)
            false_positives += len(fps)
            per_preset.setdefault(entry.preset, []).extend(found)
            preset_fps[entry.preset] = preset_fps.get(entry.preset, 0) + len(fps)
        overall = summarize(matches, false_positives)
        overall.extra["images_per_second"] = len(images) / seconds if seconds > 0 else float("nan")
        if any(entry.frame is not None for entry in truth):
            overall.extra.update(sequence_jitter(matches))
            overall.extra.update(_tracked(truth, outputs, SEQUENCE_FPS))
        report.backends[backend] = {
            "overall": overall.as_dict(),
            "presets": {k: summarize(v, preset_fps[k]).as_dict() for k, v in per_preset.items()},
            "distance_m": {
                k: s.as_dict() for k, s in _bins(matches, "distance", DISTANCE_BINS).items()
            },
            "tilt_deg": {k: s.as_dict() for k, s in _bins(matches, "tilt_deg", TILT_BINS).items()},
            "_matches": matches,
        }
    if report_dir is not None:
        _write_report(report, Path(report_dir))
    return report


def _write_report(report: EvalReport, folder: Path) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    clean = {
        "folder": report.folder,
        "backends": {
            name: {k: v for k, v in data.items() if not k.startswith("_")}
            for name, data in report.backends.items()
        },
    }
    (folder / "report.json").write_text(json.dumps(clean, indent=2, default=float) + "\n")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # the optional 'plot' extra
        return
    fig_d, ax_d = plt.subplots(figsize=(6, 4))
    fig_t, ax_t = plt.subplots(figsize=(6, 4))
    fig_h, ax_h = plt.subplots(figsize=(6, 4))
    for name, data in report.backends.items():
        found = [m for m in data["_matches"] if m.detection is not None]
        dist = np.array([m.distance for m in found])
        tilt = np.array([m.tilt_deg for m in found])
        rot = np.array([m.rotation_error_deg for m in found])
        ax_d.scatter(dist, rot, s=8, label=name)
        ax_t.scatter(tilt, rot, s=8, label=name)
        ax_h.hist(rot[np.isfinite(rot)], bins=40, alpha=0.6, label=name)
    for ax, xlabel, fig, file in (
        (ax_d, "distance (m)", fig_d, "rotation_vs_distance.png"),
        (ax_t, "tilt (deg)", fig_t, "rotation_vs_tilt.png"),
        (ax_h, "rotation error (deg)", fig_h, "rotation_histogram.png"),
    ):
        ax.set_xlabel(xlabel)
        ax.set_ylabel("rotation error (deg)" if ax is not ax_h else "tags")
        ax.legend()
        fig.tight_layout()
        fig.savefig(folder / file, dpi=100)
        plt.close(fig)


def _tracked(
    truth: Sequence[Any], outputs: Sequence[Sequence[Detection]], fps: float
) -> dict[str, float]:
    """A sequence's frames through a :class:`posekit.Tracker` (frame times index / ``fps``,
    later frames voting for :data:`posekit.track.LAG_S` as in ``posekit track``),
    plain and with ``smooth`` (:data:`SMOOTH_S`): their jitter, and the share of posed
    sightings after the first :data:`WARMUP_FRAMES` frames whose pose is the flipped one
    (``Match.flipped``), per frame and tracked."""
    order = sorted(range(len(truth)), key=lambda i: truth[i].frame)
    out: dict[str, float] = {}
    for label, smooth in (("tracked", None), ("smoothed", SMOOTH_S)):
        resolved = track_sequence(
            ((truth[i].frame / fps, outputs[i]) for i in order), lag_s=LAG_S, smooth=smooth
        )
        matches: list[Match] = []
        late: list[Match] = []
        single: list[Match] = []
        for i, tracked in zip(order, resolved, strict=True):
            found, _extra = match_detections(tracked, list(truth[i].tags))
            matches.extend(found)
            if truth[i].frame >= WARMUP_FRAMES:
                late.extend(found)
                if smooth is None:
                    single.extend(match_detections(outputs[i], list(truth[i].tags))[0])
        jitter = sequence_jitter(matches)
        out[f"{label}_jitter_position_mm"] = jitter["jitter_position_mm"]
        out[f"{label}_jitter_rotation_deg"] = jitter["jitter_rotation_deg"]
        if smooth is None:
            out["wrong_rate"] = _wrong_rate(single)
            out["tracked_wrong_rate"] = _wrong_rate(late)
            out["tracked_costly_wrong_rate"] = _wrong_rate(late, FLIP_COST_DEG)
    return out


#: Frames at the start of a sequence left out of the wrong-solution rates (a track needs a few
#: sightings before its vote means more than the frame's own choice).
WARMUP_FRAMES = 10
#: The smoothing window ``posekit eval`` reports the smoothed jitter with (seconds).
SMOOTH_S = 1.5
#: The frame rate ``posekit eval`` gives a sequence's frames (frames/s).
SEQUENCE_FPS = 30.0


#: A flipped pose "costs" the amount by which its rotation error exceeds the other solution's;
#: the rates are also given for flips costing more than this (degrees). Where a far tag is
#: nearly frontal, its two solutions can sit either side of the truth, equally far from it:
#: such a near tie is a flip by the count but not the mirror error the count is for.
FLIP_COST_DEG = 1.0


def _wrong_rate(matches: Sequence[Match], cost_deg: float = 0.0) -> float:
    """The share of posed sightings whose pose is the flipped one (by more than
    ``cost_deg`` of rotation error)."""
    posed = [m for m in matches if m.detection is not None and m.detection.pose is not None]
    wrong = [m for m in posed if m.flipped and m.flip_cost_deg > cost_deg]
    return len(wrong) / len(posed) if posed else float("nan")


def format_report(report: EvalReport) -> str:
    """The report as text tables, one row per group."""
    header = (
        f"{'backend':9s} {'group':16s} {'tags':>5s} {'recall':>7s} {'FP':>3s} "
        f"{'corner med/p95 px':>18s} {'rot med/p95 deg':>16s} {'range med/p95 %':>16s} "
        f"{'flips':>5s} {'flagged':>7s} {'unflagged flips':>15s} {'agree deg':>9s}"
    )
    lines = [f"posekit eval: {report.folder}", header, "-" * len(header)]
    for backend, data in report.backends.items():
        groups = [("all", data["overall"])]
        groups += [(f"preset {k}", v) for k, v in data["presets"].items()]
        groups += [(f"dist {k} m", v) for k, v in data["distance_m"].items()]
        groups += [(f"tilt {k} deg", v) for k, v in data["tilt_deg"].items()]
        for group, s in groups:
            lines.append(
                f"{backend:9s} {group:16s} {s['tags']:5d} {s['recall']:7.3f} "
                f"{s['false_positives']:3d} "
                f"{s['corner_median_px']:8.4f}/{s['corner_p95_px']:<9.4f} "
                f"{s['rotation_median_deg']:7.4f}/{s['rotation_p95_deg']:<8.4f} "
                f"{s['range_median_pct']:7.4f}/{s['range_p95_pct']:<8.4f} "
                f"{s['flips']:5d} {s.get('flagged', 0):7d} {s.get('flips_unflagged', 0):15d} "
                f"{s['pnp_agreement_max_deg']:9.1e}"
            )
        lines.append(f"{backend:9s} images/s: {data['overall']['images_per_second']:.1f}")
        if "jitter_position_mm" in data["overall"]:
            lines.append(
                f"{backend:9s} sequence jitter: position "
                f"{data['overall']['jitter_position_mm']:.3f} mm, rotation "
                f"{data['overall']['jitter_rotation_deg']:.4f} deg (frame-to-frame spread of "
                "the errors; flipped frames add to it)"
            )
        if "tracked_wrong_rate" in data["overall"]:
            o = data["overall"]
            lines.append(
                f"{backend:9s} wrong solution after frame {WARMUP_FRAMES}: per frame "
                f"{100 * o['wrong_rate']:.2f} %, tracked {100 * o['tracked_wrong_rate']:.2f} % "
                f"({100 * o['tracked_costly_wrong_rate']:.2f} % costing over {FLIP_COST_DEG:g} "
                "deg); "
                f"tracked jitter {o['tracked_jitter_position_mm']:.3f} mm, "
                f"{o['tracked_jitter_rotation_deg']:.4f} deg; with --smooth {SMOOTH_S:g}: "
                f"{o['smoothed_jitter_position_mm']:.3f} mm, "
                f"{o['smoothed_jitter_rotation_deg']:.4f} deg"
            )
    return "\n".join(lines)
