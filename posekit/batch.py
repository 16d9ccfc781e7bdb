"""Folders, globs and videos -> detection records, through one executor interface.

The batch runs through anything shaped like ``concurrent.futures.Executor`` (``submit`` and
futures): in-process for one worker, a process pool for several, and later any distributed
engine that offers the same interface. Each worker builds its detector once. Results come back
in input order whatever the worker count, with a bounded number of images in flight, so memory
stays flat over long runs. A bad image becomes a failure in the summary; the batch goes on.
On glibc a worker keeps freed memory for the next image (``_keep_freed_memory``).
"""

from __future__ import annotations

import ctypes
import glob
import multiprocessing
import os
import sys
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from concurrent.futures import Executor, Future, ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import cv2
import numpy as np
import numpy.typing as npt

from posekit.camera import Camera
from posekit.detect import Detector
from posekit.draw import annotate
from posekit.errors import PosekitError
from posekit.image import load_image
from posekit.layout import Body, Layout
from posekit.locate import CameraLocation, body_orientation, locate_camera
from posekit.orientation import Orientation
from posekit.records import SCHEMA, RecordWriter, body_record, camera_record, detection_record

__all__ = [
    "IMAGE_SUFFIXES",
    "VIDEO_SUFFIXES",
    "BatchSummary",
    "DetectorConfig",
    "InlineExecutor",
    "UnitResult",
    "annotate_files",
    "detect_files",
    "expand_inputs",
    "run_batch",
    "warn_stderr",
]

IMAGE_SUFFIXES = frozenset(
    {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".pgm", ".ppm", ".pnm"}
)
VIDEO_SUFFIXES = frozenset({".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg"})


@dataclass(frozen=True)
class DetectorConfig:
    """Everything a worker needs to build its :class:`~posekit.Detector` (picklable)."""

    families: tuple[str, ...] = ("tag36h11",)
    backend: str = "apriltag"
    camera: Camera | None = None
    tag_size: float | None = None
    tag_sizes: Mapping[Any, float] | None = None
    refine: bool = True
    options: Mapping[str, Any] = field(default_factory=dict)
    layout: Layout | None = None  # with a camera: one camera record per image (locate_camera)

    def build(self) -> Detector:
        return Detector(
            self.families,
            backend=self.backend,
            camera=self.camera,
            tag_size=self.tag_size,
            tag_sizes=self.tag_sizes,
            refine=self.refine,
            **dict(self.options),
        )


@dataclass(frozen=True)
class _Unit:
    """One image to process: a file, or a frame of a video (then ``image`` is given)."""

    source: str  # the input as the user named it
    name: str  # relative output name (annotate)
    frame: int | None = None
    image: npt.NDArray[np.uint8] | None = None


@dataclass(frozen=True)
class UnitResult:
    """What one image gave: its records, or the reason it failed."""

    source: str
    frame: int | None
    records: tuple[dict[str, Any], ...] = ()
    error: str | None = None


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


class InlineExecutor(Executor):
    """An executor that runs each call at once in the calling thread (one worker)."""

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future[Any]:
        future: Future[Any] = Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except BaseException as exc:
            future.set_exception(exc)
        return future


# Worker side ---------------------------------------------------------------------------------

_WORKER: dict[str, Any] = {}

#: glibc ``mallopt`` parameters and the values a batch worker sets (bytes).
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_TRIM_THRESHOLD = 32 << 20
_MMAP_THRESHOLD = 16 << 20


def _keep_freed_memory() -> bool:
    """On glibc, keep freed memory in the heap for the next image instead of handing it back.

    By default glibc returns the top of the heap to the kernel whenever more than about twice
    the largest recent allocation is free, and serves large arrays by ``mmap``. A worker's
    per-image arrays (the decoded image, the detector's buffers, the edge fit's arrays) then
    come back as fresh pages that fault in one by one: about 430 page faults and 0.6 ms per
    image in bench/pipeline.py. With these thresholds the worker keeps up to 32 MiB freed for
    reuse; its memory stays flat. Left alone where the user tunes malloc
    (``MALLOC_*_`` variables, ``GLIBC_TUNABLES``) and off glibc. Returns whether it was set.
    """
    if not sys.platform.startswith("linux") or any(
        key.startswith("MALLOC_") or key == "GLIBC_TUNABLES" for key in os.environ
    ):
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(
        mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD) and mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD)
    )


def _init_worker(config: DetectorConfig, annotate_dir: str | None) -> None:
    cv2.setNumThreads(1)
    _keep_freed_memory()
    _WORKER["detector"] = config.build()
    _WORKER["camera"] = config.camera
    _WORKER["layout"] = config.layout
    _WORKER["annotate_dir"] = annotate_dir


def _process_chunk(units: Sequence[_Unit]) -> list[UnitResult]:
    """Several consecutive images: each is read and searched on its own (a bad one fails
    alone), their tags are refined together (``Detector.finish``), then each is recorded."""
    detector: Detector = _WORKER["detector"]
    results: list[UnitResult | None] = [None] * len(units)
    found = []
    for i, unit in enumerate(units):
        try:
            if unit.frame == -1:
                raise PosekitError(f"{unit.source}: not a readable video.")
            image = unit.image if unit.image is not None else load_image(unit.source)
            found.append((i, image, detector.find(image)))
        except (PosekitError, OSError, cv2.error) as exc:
            results[i] = _failed(unit, exc)
    try:
        finished = detector.finish([f for _i, _image, f in found])
    except (PosekitError, OSError, cv2.error):
        finished = None  # one of them is at fault: finish them one by one
    for k, (i, image, f) in enumerate(found):
        try:
            detections = finished[k] if finished is not None else detector.finish([f])[0]
            results[i] = _record(units[i], image, detections)
        except (PosekitError, OSError, cv2.error) as exc:
            results[i] = _failed(units[i], exc)
    return [r for r in results if r is not None]


def _failed(unit: _Unit, exc: BaseException) -> UnitResult:
    frame = None if unit.frame == -1 else unit.frame
    return UnitResult(unit.source, frame, error=_name_input(unit, str(exc)))


def _record(unit: _Unit, image: npt.NDArray[Any], detections: list[Any]) -> UnitResult:
    """One image's records (and its annotated copy, when annotating)."""
    records = tuple(detection_record(unit.source, unit.frame, d) for d in detections)
    located = _locate(detections)
    if located is not None:
        records += (camera_record(unit.source, unit.frame, located),)
    records += tuple(
        body_record(unit.source, unit.frame, body, orientation)
        for body, orientation in _bodies(detections)
    )
    out_dir = _WORKER["annotate_dir"]
    if out_dir is not None:
        target = Path(out_dir) / unit.name
        target.parent.mkdir(parents=True, exist_ok=True)
        drawn = annotate(
            image if image.dtype == np.uint8 else _to8(image),
            detections,
            _WORKER["camera"],
            world2cam=None if located is None else located.cam2world.inv(),
            world_axis_length=_world_axis_length(_WORKER["layout"]),
        )
        if not cv2.imwrite(str(target), drawn):
            raise PosekitError(f"{target}: could not write the annotated image.")
    return UnitResult(unit.source, unit.frame, records)


def _locate(detections: list[Any]) -> CameraLocation | None:
    """The camera in the layout's world, when a layout is given and one of its tags is seen."""
    layout: Layout | None = _WORKER["layout"]
    camera: Camera | None = _WORKER["camera"]
    if layout is None or camera is None:
        return None
    if not any((d.family, d.id) in layout for d in detections):
        return None
    return locate_camera(detections, camera, layout)


def _bodies(detections: list[Any]) -> list[tuple[Body, Orientation]]:
    """Each layout body whose three tags were all seen once, with a pose, and its orientation."""
    layout: Layout | None = _WORKER["layout"]
    camera: Camera | None = _WORKER["camera"]
    if layout is None or camera is None or not layout.bodies:
        return []
    posed = [d for d in detections if d.pose is not None]
    out = []
    for body in layout.bodies.values():
        ids = (body.origin, body.nose, body.side)
        mine = [d for d in posed if d.id in ids]
        if sorted(d.id for d in mine) != sorted(ids):
            continue  # a tag unseen, or an id seen twice (two families): no record
        out.append((body, body_orientation(mine, body=body, camera=camera)))
    return out


def _world_axis_length(layout: Layout | None) -> float:
    return 0.0 if layout is None else 1.5 * max((tag.size for tag in layout), default=0.0)


def _name_input(unit: _Unit, message: str) -> str:
    """The message, led by the input it concerns unless it already names it."""
    where = unit.source if unit.frame is None else f"{unit.source} frame {unit.frame}"
    return message if message.startswith(unit.source) else f"{where}: {message}"


def _to8(image: npt.NDArray[Any]) -> npt.NDArray[np.uint8]:
    return np.asarray(cv2.convertScaleAbs(image, alpha=255.0 / 65535.0), dtype=np.uint8)


# Inputs --------------------------------------------------------------------------------------


def expand_inputs(paths: Sequence[str | Path], *, recursive: bool = False) -> list[tuple[str, str]]:
    """Images and videos named by paths, folders and globs, as (path, output name) pairs.

    Folders list their images (and videos) sorted; with ``recursive`` their subfolders too,
    output names keep the relative path. A path that does not exist is kept, so that it fails
    as an input of its own rather than vanishing.
    """
    items: list[tuple[str, str]] = []
    suffixes = IMAGE_SUFFIXES | VIDEO_SUFFIXES
    for raw in paths:
        text = str(raw)
        path = Path(text)
        if path.is_dir():
            pattern = "**/*" if recursive else "*"
            for file in sorted(path.glob(pattern)):
                if file.is_file() and file.suffix.lower() in suffixes:
                    items.append((str(file), str(file.relative_to(path))))
        elif glob.has_magic(text):
            for match in sorted(glob.glob(text, recursive=recursive)):
                file = Path(match)
                if file.is_file() and file.suffix.lower() in suffixes:
                    items.append((match, file.name))
        else:
            items.append((text, path.name))
    return items


def _units(items: Iterable[tuple[str, str]], every: int) -> Iterator[_Unit]:
    for source, name in items:
        if Path(source).suffix.lower() not in VIDEO_SUFFIXES:
            yield _Unit(source, name)
            continue
        capture = cv2.VideoCapture(source)
        if not capture.isOpened():
            yield _Unit(source, name, frame=-1)  # fails in the worker, with its name
            continue
        index = 0
        try:
            while True:
                ok, frame = capture.read()
                if not ok:
                    break
                if index % every == 0:
                    stem = Path(name).with_suffix("")
                    pixels = np.asarray(frame, dtype=np.uint8)
                    yield _Unit(source, f"{stem}/frame_{index:06d}.png", index, pixels)
                index += 1
        finally:
            capture.release()


def _chunks(units: Iterable[_Unit], size: int) -> Iterator[list[_Unit]]:
    chunk: list[_Unit] = []
    for unit in units:
        chunk.append(unit)
        if len(chunk) == size:
            yield chunk
            chunk = []
    if chunk:
        yield chunk


def _worker_context() -> multiprocessing.context.BaseContext:
    """How worker processes start: forked from a clean server that has imported posekit.

    Not plain fork: a child forked after the parent used OpenCV's thread pool deadlocks in its
    first OpenCV call (seen here, in ``cv2.setNumThreads``). Not spawn: each worker would
    import numpy, scipy and OpenCV afresh, about a second per run. The fork server imports
    posekit once and has run no OpenCV code, so forking from it is safe and quick.
    """
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(["posekit.batch"])
    return context


#: Images per task: their tags are refined in one fit. Four images of four tags saved about
#: 0.5 ms per image against one (bench/pipeline.py's images); two cost 0.6 ms more than four,
#: six and eight no less.
CHUNK = 4


def run_batch(
    items: Iterable[tuple[str, str]],
    config: DetectorConfig,
    *,
    workers: int = 1,
    every: int = 1,
    annotate_dir: str | Path | None = None,
    executor: Executor | None = None,
) -> Iterator[UnitResult]:
    """Process inputs in order through an executor; yields one result per image or frame.

    ``executor`` may be any ``concurrent.futures.Executor`` whose workers were initialised
    with ``_init_worker`` (as the default process pool is); by default one worker runs
    in-process and more run in a process pool, each building its detector once. On glibc a
    worker raises malloc's trim and mmap thresholds, so that freed memory is reused rather
    than faulted in afresh for every image (``_keep_freed_memory``); the in-process worker
    does so in the calling process.
    """
    if every < 1:
        raise PosekitError(f"Expected --every to be at least 1, got {every}.")
    out_dir = None if annotate_dir is None else str(annotate_dir)
    own = executor is None
    if executor is None:
        if workers <= 1:
            _init_worker(config, out_dir)
            executor = InlineExecutor()
        else:
            executor = ProcessPoolExecutor(
                max_workers=workers,
                mp_context=_worker_context(),
                initializer=_init_worker,
                initargs=(config, out_dir),
            )
    window = max(2, 2 * max(1, workers))  # chunks in flight
    pending: deque[Future[list[UnitResult]]] = deque()
    try:
        for chunk in _chunks(_units(items, every), CHUNK):
            pending.append(executor.submit(_process_chunk, chunk))
            while len(pending) >= window:
                yield from pending.popleft().result()
        while pending:
            yield from pending.popleft().result()
    finally:
        if own:
            executor.shutdown(wait=True, cancel_futures=True)


# The commands' library calls -----------------------------------------------------------------


def _open_output(out: str | Path, force: bool) -> tuple[TextIO, bool]:
    if str(out) == "-":
        return sys.stdout, False
    path = Path(out)
    if path.exists() and not force:
        raise PosekitError(f"{path}: already exists; pass --force to overwrite it.")
    path.parent.mkdir(parents=True, exist_ok=True)
    return path.open("w", encoding="utf-8", newline=""), True


def _progress(total: int | None, quiet: bool) -> Any:
    if quiet or not sys.stderr.isatty():
        return None
    from tqdm import tqdm

    return tqdm(total=total, unit="img", file=sys.stderr, leave=False)


def _drive(
    items: list[tuple[str, str]],
    config: DetectorConfig,
    writer: RecordWriter,
    *,
    workers: int | None,
    every: int,
    annotate_dir: Path | None,
    quiet: bool,
    warn: Callable[[str], None],
) -> BatchSummary:
    summary = BatchSummary()
    bar = _progress(len(items), quiet)
    start = time.perf_counter()
    try:
        for result in run_batch(
            items,
            config,
            workers=workers or os.cpu_count() or 1,
            every=every,
            annotate_dir=annotate_dir,
        ):
            summary.images += 1
            if result.error is not None:
                summary.failures.append((result.source, result.error))
                warn(f"warning: {result.error}")
            else:
                summary.tags += sum(r["schema"] == SCHEMA for r in result.records)
                writer.write(result.records)
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    summary.seconds = time.perf_counter() - start
    return summary


def warn_stderr(message: str) -> None:
    """The default warning sink: one line on stderr (shown with --quiet too, which silences
    only the progress bar and the summary)."""
    print(message, file=sys.stderr)


def _expand(inputs: Sequence[str | Path], recursive: bool) -> list[tuple[str, str]]:
    items = expand_inputs(inputs, recursive=recursive)
    if not items:
        raise PosekitError(f"No input images found in {', '.join(map(str, inputs))}.")
    return items


def detect_files(
    *,
    inputs: Sequence[str | Path],
    config: DetectorConfig,
    out: str | Path = "-",
    fmt: str = "jsonl",
    workers: int | None = None,
    every: int = 1,
    recursive: bool = False,
    force: bool = False,
    quiet: bool = False,
    warn: Callable[[str], None] = warn_stderr,
) -> BatchSummary:
    """``posekit detect``: write one record per detection to ``out`` (a file, or ``-``)."""
    items = _expand(inputs, recursive)
    stream, close = _open_output(out, force)
    try:
        return _drive(
            items,
            config,
            RecordWriter(stream, fmt),
            workers=workers,
            every=every,
            annotate_dir=None,
            quiet=quiet,
            warn=warn,
        )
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
    items = _expand(inputs, recursive)
    directory = Path(out_dir)
    records = directory / "poses.jsonl"
    if records.exists() and not force:
        raise PosekitError(f"{records}: already exists; pass --force to overwrite it.")
    directory.mkdir(parents=True, exist_ok=True)
    with records.open("w", encoding="utf-8") as stream:
        return _drive(
            items,
            config,
            RecordWriter(stream, "jsonl"),
            workers=workers,
            every=every,
            annotate_dir=directory,
            quiet=quiet,
            warn=warn,
        )
