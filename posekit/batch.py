"""The commands' library calls: inputs in, records (and annotated images) out.

:func:`detect_files` and :func:`annotate_files` expand the inputs, check the configuration
before any worker starts, open their output, and drive :func:`posekit.engines.run_batch`: a
bad image becomes a failure in the summary and the batch goes on.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from posekit.engines.local import run_batch
from posekit.errors import InvalidInputError, OutputError, OutputExistsError
from posekit.inputs import expand_inputs
from posekit.pipeline import DetectorConfig, UnitResult
from posekit.records import DETECTION_SCHEMA, RecordWriter

__all__ = [
    "BatchSummary",
    "DetectorConfig",
    "annotate_files",
    "detect_files",
    "format_for",
    "warn_stderr",
]

#: Output suffixes and the record format each one means.
FORMAT_SUFFIXES = {".csv": "csv", ".jsonl": "jsonl", ".ndjson": "jsonl", ".json": "jsonl"}


@dataclass
class BatchSummary:
    """Counts over a batch, and the failures by input."""

    images: int = 0
    tags: int = 0
    failures: list[tuple[str, str]] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def images_per_second(self) -> float:
        return self.images / self.seconds if self.seconds > 0 else float("nan")

    def line(self) -> str:
        return (
            f"{self.images} images, {self.tags} tags, {len(self.failures)} failed, "
            f"{self.images_per_second:.1f} images/s"
        )


def warn_stderr(message: str) -> None:
    """The default warning sink: one line on stderr (shown with --quiet too, which silences
    only the progress bar and the summary)."""
    print(message, file=sys.stderr)


def format_for(out: str | Path, fmt: str | None) -> str:
    """The record format for an output: ``fmt`` if given, else by the file's suffix
    (``.csv`` is CSV; anything else, and ``-``, JSON Lines). A suffix that says the other
    format than ``fmt`` is refused rather than written in the wrong one."""
    implied = FORMAT_SUFFIXES.get(Path(str(out)).suffix.lower()) if str(out) != "-" else None
    if fmt is None:
        return implied or "jsonl"
    if fmt not in ("jsonl", "csv"):
        raise InvalidInputError(f"Expected format 'jsonl' or 'csv', got {fmt!r}.")
    if implied is not None and implied != fmt:
        raise InvalidInputError(
            f"Expected an output name that fits format {fmt!r}, got {str(out)!r} "
            f"(a {implied} name)."
        )
    return fmt


def _open_output(out: str | Path, force: bool) -> tuple[TextIO, bool]:
    if str(out) == "-":
        return sys.stdout, False
    path = Path(out)
    if path.exists() and not force:
        raise OutputExistsError(f"{path}: already exists.")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        return path.open("w", encoding="utf-8", newline=""), True
    except OSError as exc:
        raise OutputError(f"{path}: cannot write the output: {exc.strerror or exc}.") from exc


def _progress(total: int | None, quiet: bool) -> Any:
    if quiet or not sys.stderr.isatty():
        return None
    from tqdm import tqdm

    return tqdm(total=total, unit="img", file=sys.stderr, leave=False)


def _drive(
    results: Iterator[UnitResult],
    total: int,
    writer: RecordWriter,
    *,
    quiet: bool,
    warn: Callable[[str], None],
) -> BatchSummary:
    summary = BatchSummary()
    bar = _progress(total, quiet)
    start = time.perf_counter()
    try:
        for result in results:
            summary.images += 1
            if result.error is not None:
                summary.failures.append((result.source, result.error))
                warn(f"warning: {result.error}")
            else:
                summary.tags += sum(r["schema"] == DETECTION_SCHEMA for r in result.records)
                writer.write(result.records)
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    summary.seconds = time.perf_counter() - start
    return summary


def _prepare(
    inputs: Sequence[str | Path],
    config: DetectorConfig,
    workers: int | None,
    every: int,
    recursive: bool,
    annotate_dir: Path | None = None,
) -> tuple[Iterator[UnitResult], int]:
    """The batch's results (not started) and the input count, once everything but the output
    is checked (``run_batch`` checks the configuration when called)."""
    items = expand_inputs(inputs, recursive=recursive)
    if not items:
        raise InvalidInputError(f"No input images found in {', '.join(map(str, inputs))}.")
    count = workers if workers is not None else os.cpu_count() or 1
    results = run_batch(items, config, workers=count, every=every, annotate_dir=annotate_dir)
    return results, len(items)


def detect_files(
    *,
    inputs: Sequence[str | Path],
    config: DetectorConfig,
    out: str | Path = "-",
    fmt: str | None = None,
    workers: int | None = None,
    every: int = 1,
    recursive: bool = False,
    force: bool = False,
    quiet: bool = False,
    warn: Callable[[str], None] = warn_stderr,
) -> BatchSummary:
    """``posekit detect``: write one record per detection to ``out`` (a file, or ``-``).

    ``fmt`` is ``"jsonl"`` or ``"csv"``; by default it follows ``out``'s suffix
    (:func:`format_for`). Nothing is created before the configuration has been checked.
    """
    fmt = format_for(out, fmt)
    results, total = _prepare(inputs, config, workers, every, recursive)
    stream, close = _open_output(out, force)
    try:
        return _drive(results, total, RecordWriter(stream, fmt), quiet=quiet, warn=warn)
    finally:
        if close:
            stream.close()


def annotate_files(
    *,
    inputs: Sequence[str | Path],
    out_dir: str | Path,
    config: DetectorConfig,
    workers: int | None = None,
    every: int = 1,
    recursive: bool = False,
    force: bool = False,
    quiet: bool = False,
    warn: Callable[[str], None] = warn_stderr,
) -> BatchSummary:
    """``posekit annotate``: annotated images under ``out_dir`` and ``out_dir/poses.jsonl``."""
    directory = Path(out_dir)
    results, total = _prepare(inputs, config, workers, every, recursive, directory)
    records = directory / "poses.jsonl"
    if records.exists() and not force:
        raise OutputExistsError(f"{records}: already exists.")
    try:
        directory.mkdir(parents=True, exist_ok=True)
        stream = records.open("w", encoding="utf-8")
    except OSError as exc:
        raise OutputError(f"{records}: cannot write the output: {exc.strerror or exc}.") from exc
    with stream:
        return _drive(results, total, RecordWriter(stream, "jsonl"), quiet=quiet, warn=warn)
