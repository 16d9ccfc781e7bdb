"""The demo behind ``make demo``: generate a small set, annotate it, evaluate it."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from data_synth.dataset import write_dataset
from data_synth.report import EvalReport, evaluate_dataset, format_report
from posekit.batch import BatchSummary, DetectorConfig, annotate_files
from posekit.camera import Camera
from posekit.errors import OutputExistsError

__all__ = ["DemoResult", "run_demo"]


@dataclass(frozen=True)
class DemoResult:
    data: Path
    annotated: Path
    report_dir: Path
    annotate: BatchSummary
    report: EvalReport

    def text(self) -> str:
        return "\n".join(
            [
                format_report(self.report),
                "",
                f"synthetic images and truth: {self.data}",
                f"annotated images and poses.jsonl: {self.annotated} ({self.annotate.line()})",
                f"report.json and plots: {self.report_dir}",
            ]
        )


def run_demo(
    *,
    out_dir: str | Path = "demo-out",
    scenes: int = 12,
    workers: int | None = None,
    force: bool = False,
) -> DemoResult:
    """Render ``scenes`` standard scenes, annotate them, evaluate them against their truth."""
    root = Path(out_dir)
    if (root / "data" / "truth.jsonl").exists() and not force:
        raise OutputExistsError(f"{root}: demo output already exists.")
    data = root / "data"
    write_dataset(out=data, preset="standard", scenes=scenes, seed=2026, force=True)
    camera = Camera.from_file(data / "camera.yaml")
    annotated = root / "annotated"
    summary = annotate_files(
        inputs=[data / "images"],
        out_dir=annotated,
        config=DetectorConfig(camera=camera, tag_size=0.16),
        workers=workers,
        force=True,
        quiet=True,
    )
    report_dir = root / "report"
    report = evaluate_dataset(folder=data, backends=("apriltag", "aruco"), report_dir=report_dir)
    return DemoResult(data, annotated, report_dir, summary, report)
