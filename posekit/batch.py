"""The commands' library calls: inputs in, records (and annotated images) out.

:func:`detect_files` and :func:`annotate_files` expand the inputs, check the configuration
before any worker starts, open their output, and drive :func:`posekit.engines.run_batch` (the
local engine) or :func:`posekit.engines.cluster.run_on_dask` (the Dask engine): a bad image
becomes a failure in the summary and the batch goes on.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Executor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import yaml

from posekit.camera import Camera
from posekit.draw import annotate
from posekit.engines import dask_engine
from posekit.engines.local import as_client, run_batch
from posekit.errors import InvalidInputError, OutputError, OutputExistsError
from posekit.inputs import expand_inputs, frame_rate, is_live, read_live
from posekit.locate import locate_from_pose
from posekit.mapping import SOLVERS, solve_map
from posekit.orientation import angle_between
from posekit.pipeline import (
    DetectorConfig,
    Pipeline,
    UnitResult,
    world_axis_length,
    write_annotated,
)
from posekit.records import (
    CAMERA_SCHEMA,
    DETECTION_SCHEMA,
    ParquetWriter,
    RecordWriter,
    camera_record,
    detection_record,
)
from posekit.track import LAG_S, Resolved, Tracker
from posekit.transform import Transform
from posekit.validation import check_number, check_positive
from posekit.video import DEFAULT_FPS, VideoSink

if TYPE_CHECKING:
    from posekit.detection import Detection
    from posekit.layout import Layout, TagKey
    from posekit.mapping import MapSolution

__all__ = [
    "ENGINES",
    "FORMATS",
    "BatchSummary",
    "DetectorConfig",
    "annotate_files",
    "detect_files",
    "format_for",
    "map_files",
    "track_files",
    "warn_stderr",
]

#: Record formats: JSON Lines (every record), and CSV and Parquet (detections only).
FORMATS = ("jsonl", "csv", "parquet")
#: Output suffixes and the record format each one means.
FORMAT_SUFFIXES = {
    ".csv": "csv",
    ".jsonl": "jsonl",
    ".ndjson": "jsonl",
    ".json": "jsonl",
    ".parquet": "parquet",
    ".pq": "parquet",
}
#: Where a batch runs: this machine's processes, or a Dask cluster.
ENGINES = ("local", "dask")


class _Writer(Protocol):
    def write(self, records: Sequence[dict[str, Any]]) -> None: ...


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
    (``.csv`` is CSV, ``.parquet`` Parquet; anything else, and ``-``, JSON Lines). A suffix
    that says another format than ``fmt`` is refused rather than written in the wrong one."""
    implied = FORMAT_SUFFIXES.get(Path(str(out)).suffix.lower()) if str(out) != "-" else None
    if fmt is None:
        return implied or "jsonl"
    if fmt not in FORMATS:
        raise InvalidInputError(f"Expected format 'jsonl', 'csv' or 'parquet', got {fmt!r}.")
    if implied is not None and implied != fmt:
        raise InvalidInputError(
            f"Expected an output name that fits format {fmt!r}, got {str(out)!r} "
            f"(a {implied} name)."
        )
    return fmt


@contextlib.contextmanager
def _output(out: str | Path, fmt: str, force: bool) -> Iterator[_Writer]:
    """The record writer of an output file (or ``-``, stdout), closed on exit."""
    binary = fmt == "parquet"
    if str(out) == "-":
        stream: Any = sys.stdout.buffer if binary else sys.stdout
        close = False
    else:
        path = Path(out)
        if path.exists() and not force:
            raise OutputExistsError(f"{path}: already exists.")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            stream = path.open("wb") if binary else path.open("w", encoding="utf-8", newline="")
        except OSError as exc:
            raise OutputError(f"{path}: cannot write the output: {exc.strerror or exc}.") from exc
        close = True
    try:
        if binary:
            parquet = ParquetWriter(stream)
            try:
                yield parquet
            finally:
                parquet.close()
        else:
            yield RecordWriter(stream, fmt)
    finally:
        if close:
            stream.close()
        else:
            stream.flush()


def _progress(total: int | None, quiet: bool) -> Any:
    if quiet or not sys.stderr.isatty():
        return None
    from tqdm import tqdm

    return tqdm(total=total, unit="img", file=sys.stderr, leave=False)


def _drive(
    results: Iterator[UnitResult],
    total: int | None,
    writer: _Writer,
    *,
    quiet: bool,
    warn: Callable[[str], None],
    keep: Callable[[UnitResult], None] | None = None,
    rewrite: Callable[[UnitResult], Sequence[dict[str, Any]]] | None = None,
    finish: Callable[[], Sequence[dict[str, Any]]] | None = None,
) -> BatchSummary:
    """Write each result's records (or what ``rewrite`` makes of the result, and at the end
    what ``finish`` gives), count, warn."""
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
                records = result.records if rewrite is None else rewrite(result)
                summary.tags += sum(r["schema"] == DETECTION_SCHEMA for r in records)
                writer.write(records)
                if keep is not None:
                    keep(result)
            if bar is not None:
                bar.update(1)
        if finish is not None:
            records = finish()
            summary.tags += sum(r["schema"] == DETECTION_SCHEMA for r in records)
            writer.write(records)
    finally:
        if bar is not None:
            bar.close()
    summary.seconds = time.perf_counter() - start
    return summary


@contextlib.contextmanager
def _batch(
    inputs: Sequence[str | Path],
    config: DetectorConfig,
    options: _Engine,
    every: int,
    recursive: bool,
    annotate_dir: Path | None = None,
    items: list[tuple[str, str]] | None = None,
) -> Iterator[tuple[Iterator[UnitResult], int]]:
    """The batch's results (not started) and the input count, once everything but the output
    is checked; the engine (a Dask client it started) is shut down on exit. ``items``: the
    inputs as the caller expanded them (``expand_inputs``), so that a folder still being
    written to is listed once."""
    if items is None:
        items = expand_inputs(inputs, recursive=recursive)
    if not items:
        raise InvalidInputError(f"No input images found in {', '.join(map(str, inputs))}.")
    workers = options.workers if options.workers is not None else os.cpu_count() or 1
    client = as_client(options.executor) if options.executor is not None else None
    if options.engine == "local" and client is None:
        if options.ship_bytes:
            raise InvalidInputError("Expected ship_bytes only with the Dask engine.")
        if options.scheduler is not None:
            raise InvalidInputError("Expected a scheduler address only with the Dask engine.")
        yield (
            run_batch(
                items,
                config,
                workers=workers,
                every=every,
                annotate_dir=annotate_dir,
                executor=options.executor,
            ),
            len(items),
        )
        return
    cluster = dask_engine()
    with contextlib.ExitStack() as stack:
        if client is None:
            cluster.check_batch(config, every=every)  # before a cluster starts
            client = stack.enter_context(cluster.start_client(options.scheduler, workers=workers))
        results = cluster.run_on_dask(
            items,
            config,
            client,
            every=every,
            annotate_dir=annotate_dir,
            ship_bytes=options.ship_bytes,
        )
        yield results, len(items)


@dataclass(frozen=True)
class _Engine:
    engine: str = "local"
    workers: int | None = None
    scheduler: str | None = None
    ship_bytes: bool = False
    executor: Executor | Any | None = None

    def __post_init__(self) -> None:
        if self.engine not in ENGINES:
            raise InvalidInputError(f"Expected engine 'local' or 'dask', got {self.engine!r}.")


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
    engine: str = "local",
    scheduler: str | None = None,
    ship_bytes: bool = False,
    executor: Executor | Any | None = None,
) -> BatchSummary:
    """``posekit detect``: write one record per detection to ``out`` (a file, or ``-``).

    ``fmt`` is ``"jsonl"``, ``"csv"`` or ``"parquet"``; by default it follows ``out``'s suffix
    (:func:`format_for`). Nothing is created before the configuration has been checked.

    ``engine`` is ``"local"`` (``workers`` processes here) or ``"dask"``: the cluster of the
    scheduler at ``scheduler`` (``tcp://HOST:8786``), or else a ``LocalCluster`` of
    ``workers`` processes, started and shut down by the call; ``ship_bytes`` sends each image
    to the workers from here (docs/scale.md). An ``executor`` (a
    ``concurrent.futures.Executor`` whose workers ran
    :func:`~posekit.engines.local.init_worker`, or a ``distributed.Client``) runs the batch
    instead, and is left running.
    """
    fmt = format_for(out, fmt)
    options = _Engine(engine, workers, scheduler, ship_bytes, executor)
    with (
        _batch(inputs, config, options, every, recursive) as (results, total),
        _output(out, fmt, force) as writer,
    ):
        return _drive(results, total, writer, quiet=quiet, warn=warn)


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
    engine: str = "local",
    scheduler: str | None = None,
    ship_bytes: bool = False,
    executor: Executor | Any | None = None,
    frames: bool = False,
) -> BatchSummary:
    """``posekit annotate``: annotated images under ``out_dir`` and ``out_dir/poses.jsonl``.

    A video's annotated frames are written as a video, ``out_dir/<stem>.mp4`` at the input's
    frame rate over ``every`` (:class:`posekit.video.VideoSink`), or with ``frames`` as one
    PNG per frame. ``engine``, ``scheduler``, ``ship_bytes`` and ``executor`` as for
    :func:`detect_files`; without ``ship_bytes`` Dask workers write the images into ``out_dir``
    themselves.
    """
    directory = Path(out_dir)
    records = directory / "poses.jsonl"
    options = _Engine(engine, workers, scheduler, ship_bytes, executor)
    if not frames:
        config = replace(config, keep_images="video", keep_detections=True)
    with (
        _batch(inputs, config, options, every, recursive, directory) as (results, total),
        VideoSink(directory) as videos,
    ):
        if records.exists() and not force:
            raise OutputExistsError(f"{records}: already exists.")
        rates = _FrameRates(every)

        def keep(result: UnitResult) -> None:
            if result.image is not None:
                drawn = _draw(result, list(result.detections or ()), config)
                videos.write(_name(result), drawn, rates.of(result.source))

        with _output(records, "jsonl", force=True) as writer:
            return _drive(results, total, writer, quiet=quiet, warn=warn, keep=keep)


def track_files(
    *,
    inputs: Sequence[str | Path],
    config: DetectorConfig,
    out: str | Path = "-",
    fmt: str | None = None,
    fps: float | None = None,
    smooth: float | None = None,
    max_gap_s: float = 1.0,
    lag_s: float | None = None,
    annotate_dir: str | Path | None = None,
    frames: bool = False,
    max_frames: int | None = None,
    workers: int | None = None,
    every: int = 1,
    recursive: bool = False,
    force: bool = False,
    quiet: bool = False,
    warn: Callable[[str], None] = warn_stderr,
    engine: str = "local",
    scheduler: str | None = None,
    ship_bytes: bool = False,
    executor: Executor | Any | None = None,
) -> BatchSummary:
    """``posekit track``: the records of ``detect``, each tag's pose resolved over time by a
    :class:`posekit.Tracker` per input (a video, a folder of frames in name order, or a live
    source: a camera index such as ``"0"`` or a stream URL, read through
    ``cv2.VideoCapture``).

    Frame times (``time_s``) are the video's timestamps, a live source's, or for image files
    their index in their input over ``fps`` (default :data:`posekit.video.DEFAULT_FPS`).
    ``smooth``, ``max_gap_s`` and ``lag_s`` go to the tracker; ``lag_s`` defaults to
    :data:`posekit.track.LAG_S` for recorded inputs and 0 for a live source. With
    ``annotate_dir``, the tracked poses are drawn: videos and live sources as videos (PNG
    frames with ``frames``), images as PNGs.
    ``max_frames`` stops a live source after that many frames. The engine arguments are
    :func:`detect_files`' (results reach the tracker in frame order whichever engine runs);
    a live source is read and searched here.
    """
    fmt = format_for(out, fmt)
    rate = DEFAULT_FPS if fps is None else check_positive(fps, "fps")
    names = [str(i) for i in inputs]
    live = [n for n in names if is_live(n)]
    if live and len(names) > 1:
        raise InvalidInputError(f"Expected a live source on its own, got {', '.join(names)}.")
    sequence: dict[str, int] = {}  # each path's input
    position: dict[str, int] = {}  # an image file's place in its input: its time over fps
    # Listed once: the batch runs on these, so a frame that lands in a folder after this has
    # no time to miss (and a camera may be writing into the folder as it is tracked).
    items: list[tuple[str, str]] = []
    for k, name in enumerate(names):
        expanded = [] if is_live(name) else expand_inputs([name], recursive=recursive)
        items += expanded
        found = dict.fromkeys(p for p, _out in expanded)
        for index, path in enumerate(p for p in found if p not in sequence):
            sequence[path], position[path] = k, index
    lag = (0.0 if live else LAG_S) if lag_s is None else check_number(lag_s, "lag_s", low=0.0)
    trackers = [Tracker(max_gap_s=max_gap_s, lag_s=lag, smooth=smooth) for _ in names]
    config = replace(
        config, keep_detections=True, keep_images="all" if annotate_dir is not None else "none"
    )
    rates = _FrameRates(every)
    with contextlib.ExitStack() as stack:
        if live:
            pipeline = Pipeline(config)  # checks the configuration before the source opens
            units = read_live(live[0], every=every, max_frames=max_frames)
            results: Iterator[UnitResult] = (r for u in units for r in pipeline.process([u]))
            total = None
        else:
            options = _Engine(engine, workers, scheduler, ship_bytes, executor)
            batch = _batch(inputs, config, options, every, recursive, items=items)
            results, total = stack.enter_context(batch)
        writer = stack.enter_context(_output(out, fmt, force))
        videos = None if annotate_dir is None else stack.enter_context(VideoSink(annotate_dir))

        def emit(frame: Resolved) -> list[dict[str, Any]]:
            result: UnitResult = frame.item
            tracked, time_s = frame.detections, frame.time_s
            records = [detection_record(result.source, result.frame, d, time_s) for d in tracked]
            for record in result.records:
                if record["schema"] == CAMERA_SCHEMA:
                    record = _camera_from_track(record, tracked, config, result)
                if record["schema"] != DETECTION_SCHEMA:
                    records.append({**record, "time_s": round(time_s, 6)})
            if videos is not None and result.image is not None:
                drawn = _draw(result, tracked, config, records)
                name = _name(result)
                if result.frame is not None and not frames:
                    fps_out = rates.of(result.source) if not live else None
                    videos.write(name, drawn, fps_out)
                else:
                    write_annotated(videos.folder / name, drawn)
            return records

        current = [0]

        def rewrite(result: UnitResult) -> list[dict[str, Any]]:
            k = sequence.get(result.source, 0)
            records = []
            if k != current[0]:  # a new input: the previous one's held frames first
                records += [r for f in trackers[current[0]].flush() for r in emit(f)]
                current[0] = k
            time_s = result.time_s
            if time_s is None:  # an image file: a failed one before it still took its time
                time_s = position.get(result.source, 0) / rate
            ready = trackers[k].push(list(result.detections or ()), time_s, result)
            return records + [r for f in ready for r in emit(f)]

        def finish() -> list[dict[str, Any]]:
            return [r for t in trackers for f in t.flush() for r in emit(f)]

        return _drive(
            results, total, writer, quiet=quiet, warn=warn, rewrite=rewrite, finish=finish
        )


def _camera_from_track(
    record: dict[str, Any], tracked: list[Detection], config: DetectorConfig, result: UnitResult
) -> dict[str, Any]:
    """A camera record solved from one layout tag alone, re-solved from the tag's tracked
    solution where the track chose the other one (``locate_from_pose``); else as it is."""
    if len(record["tags_used"]) != 1 or config.layout is None:
        return record
    family, _, number = record["tags_used"][0].rpartition(":")
    key = (family, int(number))
    mine = [d for d in tracked if (d.family, d.id) == key and d.pose]
    camera = _camera_of(config, result)
    if len(mine) != 1 or camera is None:
        return record
    pose = mine[0].pose
    assert pose is not None
    c2w = record["cam2world"]
    implied = (Transform(c2w["R"], c2w["t"]).inv() * config.layout[key].tag2world).R
    if pose.alternative is None or angle_between(implied, pose.tag2cam.R) <= angle_between(
        implied, pose.alternative.tag2cam.R
    ):
        return record  # the camera has the tracked solution already
    located = locate_from_pose(mine[0], camera, config.layout)
    wpilib = config.layout.world == "wpilib"
    return camera_record(result.source, result.frame, located, wpilib=wpilib)


class _FrameRates:
    """Each video's frame rate over ``every`` (what its annotated video is written at)."""

    def __init__(self, every: int) -> None:
        self.every = every
        self._rates: dict[str, float | None] = {}

    def of(self, source: str) -> float | None:
        if source not in self._rates:
            fps = frame_rate(source)
            self._rates[source] = None if fps is None else fps / self.every
        return self._rates[source]


def _name(result: UnitResult) -> str:
    """A result's output name (a video frame's ``<stem>/frame_NNNNNN.png``)."""
    return result.name if result.name is not None else Path(result.source).name


def _draw(
    result: UnitResult,
    detections: list[Detection],
    config: DetectorConfig,
    records: Sequence[dict[str, Any]] | None = None,
) -> Any:
    """A result's image annotated with ``detections`` (and the world axes of its camera
    record, with a layout: of ``records`` where given, else the result's own)."""
    assert result.image is not None
    world2cam = None
    for record in result.records if records is None else records:
        if record["schema"] == CAMERA_SCHEMA:
            c2w = record["cam2world"]
            world2cam = Transform(c2w["R"], c2w["t"]).inv()
    length = world_axis_length(config.layout)
    camera = _camera_of(config, result)
    return annotate(result.image, detections, camera, world2cam=world2cam, world_axis_length=length)


def _camera_of(config: DetectorConfig, result: UnitResult) -> Camera | None:
    """The camera a result was posed with: its own, the configuration's, or one from the
    field of view and the kept image's size."""
    if result.camera is not None or config.camera is not None:
        return result.camera if result.camera is not None else config.camera
    if config.hfov_deg is not None and result.image is not None:
        height, width = result.image.shape[:2]
        return Camera.from_fov(int(width), int(height), config.hfov_deg)
    return None


def map_files(
    *,
    inputs: Sequence[str | Path],
    config: DetectorConfig,
    out: str | Path,
    origin: TagKey | None = None,
    fixed: Layout | None = None,
    workers: int | None = None,
    every: int = 1,
    recursive: bool = False,
    force: bool = False,
    quiet: bool = False,
    warn: Callable[[str], None] = warn_stderr,
    engine: str = "local",
    scheduler: str | None = None,
    ship_bytes: bool = False,
    executor: Executor | Any | None = None,
    solver: str = "lm",
) -> tuple[MapSolution, BatchSummary]:
    """``posekit map``: detect the tags of every input, map them
    (:func:`posekit.mapping.solve_map`) and write the layout to ``out`` (YAML).

    ``config`` needs a camera and the tags' sizes; ``origin``, ``fixed`` and ``solver`` as
    for ``solve_map``; the engine arguments as for :func:`detect_files`. Returns the map and
    the detection batch's summary (failed inputs are left out of the map).
    """
    camera = config.camera
    if camera is None:
        raise InvalidInputError("Expected a calibrated camera to map with, got none.")
    if solver not in SOLVERS:  # before the detection, not after it
        raise InvalidInputError(
            f"Expected solver to be one of {', '.join(SOLVERS)}, got {solver!r}."
        )
    target = Path(out)
    if target.exists() and not force:
        raise OutputExistsError(f"{target}: already exists.")
    options = _Engine(engine, workers, scheduler, ship_bytes, executor)
    per_image: list[list[Detection]] = []
    names: list[str] = []

    def keep(result: UnitResult) -> None:
        per_image.append(list(result.detections or ()))
        names.append(result.source if result.frame is None else f"{result.source}#{result.frame}")

    config = replace(config, keep_detections=True, layout=None)
    with _batch(inputs, config, options, every, recursive) as (results, total):
        summary = _drive(results, total, _Discard(), quiet=quiet, warn=warn, keep=keep)
    solution = solve_map(per_image, camera, origin=origin, fixed=fixed, names=names, solver=solver)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(
            yaml.safe_dump(solution.layout.as_dict(), sort_keys=False), encoding="utf-8"
        )
    except OSError as exc:
        raise OutputError(f"{target}: cannot write the layout: {exc.strerror or exc}.") from exc
    return solution, summary


class _Discard:
    """A writer of no records (``map_files`` keeps the detections instead)."""

    def write(self, records: Sequence[dict[str, Any]]) -> None:
        pass
