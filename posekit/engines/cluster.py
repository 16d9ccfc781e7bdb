"""The Dask engine: a batch's tasks on a Dask cluster, every result taken exactly once, in order.

A task is a few consecutive images (:data:`IMAGES_PER_TASK`, read by the worker from their
paths, or shipped as bytes) or a range of a video's frames (the worker opens the
video and seeks to it), so that a video is never shipped whole. Each worker process gets a
:class:`PosekitWorker` plugin (``client.register_plugin``, which Dask also applies to workers
that replace dead ones); the plugin builds one :class:`~posekit.pipeline.Pipeline` per worker
thread, since a detector is not shared across threads.

Exactly once: each task is submitted once, under its own key, and the client takes one result
per task, in input order, with a bounded number of tasks in flight. A worker that dies loses
its results; Dask's scheduler re-runs the tasks it held. A task that was on
``distributed.scheduler.allowed-failures`` dying workers fails with ``KilledWorker``; its
images (or frames) are then run once more one by one, and the one that kills workers again is
named as a failed input. Nothing else is ever resubmitted, so no record is duplicated.
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
import uuid
from collections import deque
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2
import dask
from distributed import (
    CancelledError,
    Client,
    Future,
    KilledWorker,
    LocalCluster,
    Worker,
    WorkerPlugin,
    get_worker,
)
from distributed.core import Status

import posekit
from posekit.engines.local import _DIED, CHUNK, _chunks, check_batch, keep_freed_memory
from posekit.errors import EngineError, ImageError, PosekitError
from posekit.image import read_image_bytes
from posekit.inputs import VIDEO_SUFFIXES, FrameRange, Unit, frame_count, read_frames
from posekit.pipeline import DetectorConfig, Pipeline, UnitResult, write_annotated

__all__ = [
    "IMAGES_PER_TASK",
    "VIDEO_TASK_FRAMES",
    "PosekitWorker",
    "dask_setup",
    "iter_tasks",
    "run_on_dask",
    "run_task",
    "start_client",
]

#: Images per task: refined :data:`~posekit.engines.local.CHUNK` at a time, as the local
#: engine refines them (the same records), but sent four chunks at a time, so that the
#: scheduler's and the client's work per task is spread over more images.
IMAGES_PER_TASK = 4 * CHUNK

#: Frames of a video read per task (of those kept by ``every``): enough that the seek which
#: starts a task (back to a key frame, then decoding forward) is a small part of it.
VIDEO_TASK_FRAMES = 64

#: Seconds to wait for a scheduler named by its address to answer.
CONNECT_TIMEOUT = 10

#: What a task is: consecutive image units, or a range of one video's frames.
Task = list[Unit] | FrameRange


# Worker side ---------------------------------------------------------------------------------


class PosekitWorker(WorkerPlugin):
    """A Dask worker plugin: the batch's configuration, and one pipeline per worker thread.

    ``setup`` runs on every worker the plugin reaches, replacement workers included. It checks
    that the worker runs the client's posekit version, makes
    OpenCV single-threaded (the worker's threads are the parallelism) and keeps freed memory
    for the next image (:func:`~posekit.engines.local.keep_freed_memory`). Dask's nanny starts
    each worker with ``MALLOC_TRIM_THRESHOLD_=65536`` (its
    ``distributed.nanny.pre-spawn-environ``), which hands freed pages back after every image:
    the worker computed 27 % slower than the local engine's with it (bench/scale.py). That
    setting is overridden where it is Dask's own; one the user exported is left alone.
    """

    def __init__(
        self, config: DetectorConfig, annotate_dir: str | None, return_annotated: bool
    ) -> None:
        self.config = config
        self.annotate_dir = annotate_dir
        self.return_annotated = return_annotated
        self.version = posekit.__version__
        self._local = threading.local()

    def __getstate__(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if k != "_local"}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._local = threading.local()

    def setup(self, worker: Worker) -> None:
        if posekit.__version__ != self.version:
            raise EngineError(
                f"Expected posekit {self.version} on Dask worker {worker.address} (the "
                f"client's), got {posekit.__version__}."
            )
        cv2.setNumThreads(1)
        keep_freed_memory(ignore=_dask_environment())

    def teardown(self, worker: Worker) -> None:
        self._local = threading.local()

    def pipeline(self) -> Pipeline:
        """This thread's pipeline, built on first use."""
        pipeline: Pipeline | None = getattr(self._local, "pipeline", None)
        if pipeline is None:
            pipeline = Pipeline(
                self.config, self.annotate_dir, return_annotated=self.return_annotated
            )
            self._local.pipeline = pipeline
        return pipeline


def _dask_environment() -> list[str]:
    """The variables of this process's environment that are the values Dask's nanny sets."""
    preset = dask.config.get("distributed.nanny.pre-spawn-environ", default={}) or {}
    return [key for key, value in preset.items() if os.environ.get(key) == str(value)]


def run_task(plugin: str, task: Task) -> list[UnitResult]:
    """A task, on a worker that has the plugin registered as ``plugin``: one result per image
    (or kept frame), in order."""
    worker_plugin = get_worker().plugins[plugin]
    assert isinstance(worker_plugin, PosekitWorker)
    pipeline = worker_plugin.pipeline()
    units: Iterable[Unit] = task if isinstance(task, list) else read_frames(task)
    return [result for chunk in _chunks(units, CHUNK) for result in pipeline.process(chunk)]


class _ClosingHeartbeat(logging.Filter):
    """Drops the error a worker logs when its heartbeat to the scheduler is cut off because the
    worker itself is closing (dask/distributed#7105): a traceback on posekit's standard error
    after a batch that succeeded. The same error from a running worker is kept."""

    def __init__(self, worker: Worker) -> None:
        super().__init__()
        self.worker = worker

    def filter(self, record: logging.LogRecord) -> bool:
        closing = self.worker.status in (Status.closing, Status.closing_gracefully, Status.closed)
        return not (closing and "during heartbeat" in record.getMessage())


def dask_setup(worker: Worker) -> None:
    """Dask's preload hook, for the workers of the ``LocalCluster`` that :func:`start_client`
    starts (whose logs are posekit's standard error): their shutdown drops the
    closing-heartbeat error (:class:`_ClosingHeartbeat`)."""
    logging.getLogger("distributed.worker").addFilter(_ClosingHeartbeat(worker))


# Caller side ---------------------------------------------------------------------------------


def iter_tasks(
    items: Iterable[tuple[str, str]], *, every: int = 1, ship_bytes: bool = False
) -> Iterator[Task]:
    """The tasks of a batch, in input order: images in groups of :data:`IMAGES_PER_TASK`,
    each video in ranges of :data:`VIDEO_TASK_FRAMES`
    kept frames (the last one open-ended) that the worker reads. With ``ship_bytes`` the
    images' bytes are read here and each video is decoded here, its frames sent in groups of
    ``IMAGES_PER_TASK``, so that the workers need no access to the inputs."""
    chunk: list[Unit] = []
    span = VIDEO_TASK_FRAMES * every
    for source, name in items:
        if Path(source).suffix.lower() not in VIDEO_SUFFIXES:
            chunk.append(_image_unit(source, name, ship_bytes))
            if len(chunk) == IMAGES_PER_TASK:
                yield chunk
                chunk = []
            continue
        if ship_bytes:  # the workers may not see the video: its frames go from here
            for unit in read_frames(FrameRange(source, name, 0, None, every)):
                chunk.append(unit)
                if len(chunk) == IMAGES_PER_TASK:
                    yield chunk
                    chunk = []
            continue
        count = frame_count(source)
        if count is None:
            chunk.append(Unit(source, name, error=f"{source}: not a readable video."))
            continue
        if chunk:
            yield chunk
            chunk = []
        starts = range(0, max(count, 1), span)
        for start in starts:
            last = start == starts[-1]
            yield FrameRange(source, name, start, None if last else start + span, every, count)
    if chunk:
        yield chunk


def _image_unit(source: str, name: str, ship_bytes: bool) -> Unit:
    if not ship_bytes:
        return Unit(source, name)
    try:
        return Unit(source, name, data=read_image_bytes(source))
    except ImageError as exc:
        return Unit(source, name, error=str(exc))


@contextlib.contextmanager
def start_client(scheduler: str | None = None, *, workers: int = 1) -> Iterator[Client]:
    """A client of the scheduler at ``scheduler`` (``tcp://HOST:8786``), or of a
    ``LocalCluster`` of ``workers`` single-threaded processes on loopback, closed on exit."""
    if scheduler is not None:
        try:
            client = Client(scheduler, timeout=CONNECT_TIMEOUT)
        except (OSError, ValueError, TypeError) as exc:
            raise EngineError(f"{scheduler}: cannot connect to a Dask scheduler: {exc}") from exc
        with client:
            yield client
        return
    cluster = LocalCluster(
        n_workers=workers,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address=":0",  # a free port: no clash with another cluster
        silence_logs=logging.ERROR,
        preload=[__name__],  # dask_setup, in every worker process, replacements included
    )
    with cluster, Client(cluster) as client:
        yield client


def run_on_dask(
    items: Iterable[tuple[str, str]],
    config: DetectorConfig,
    client: Client,
    *,
    every: int = 1,
    annotate_dir: str | Path | None = None,
    ship_bytes: bool = False,
) -> Iterator[UnitResult]:
    """Process inputs on a Dask cluster, in order: one result per image or video frame.

    Parameters
    ----------
    items : iterable of (path, output name)
        As :func:`posekit.inputs.expand_inputs` gives them.
    config : DetectorConfig
        Checked when this is called, before anything is submitted.
    client : distributed.Client
        The cluster's client. Its workers import posekit (the same version) and, unless
        ``ship_bytes``, see the input paths.
    every : int
        For videos, every ``every``-th frame.
    annotate_dir : path, optional
        Write each image annotated under this folder: by the workers, or here with
        ``ship_bytes``.
    ship_bytes : bool
        Read each image file here and send its bytes with its task, for workers that do not
        see the files; annotated images come back the same way. Videos are then decoded here
        and their frames sent, much more data than the file: workers that see a video read
        their frame ranges themselves.

    Returns
    -------
    iterator of UnitResult
        In input order, exactly one per image or kept frame, whatever workers die on the way.
    """
    check_batch(config, every=every)
    out_dir = None if annotate_dir is None else str(annotate_dir)
    return _results(items, config, client, every, out_dir, ship_bytes)


def _results(
    items: Iterable[tuple[str, str]],
    config: DetectorConfig,
    client: Client,
    every: int,
    out_dir: str | None,
    ship_bytes: bool,
) -> Iterator[UnitResult]:
    """:func:`run_on_dask`'s work, started by the first ``next``."""
    batch = f"posekit-{uuid.uuid4().hex[:12]}"
    try:
        client.register_plugin(PosekitWorker(config, out_dir, ship_bytes), name=batch)
    except OSError as exc:
        raise EngineError(f"{_scheduler(client)}: the Dask scheduler went away: {exc}") from exc
    except Exception as exc:  # raised on a worker: posekit missing there, another version
        raise EngineError(
            f"{_scheduler(client)}: a Dask worker cannot set up posekit "
            f"({type(exc).__name__}: {exc}); install posekit {posekit.__version__} where "
            "`dask worker` runs."
        ) from exc
    pending: deque[tuple[Task, Future[list[UnitResult]]]] = deque()
    window = _window(client)
    try:
        for n, task in enumerate(iter_tasks(items, every=every, ship_bytes=ship_bytes)):
            pending.append((task, client.submit(run_task, batch, task, key=f"{batch}-{n}")))
            if n % 64 == 63:
                window = _window(client)
            while len(pending) >= window:
                yield from _take(client, batch, *pending.popleft(), out_dir)
        while pending:
            yield from _take(client, batch, *pending.popleft(), out_dir)
    finally:
        for _task, future in pending:
            future.cancel()
        with contextlib.suppress(Exception):
            client.unregister_worker_plugin(batch)


def _window(client: Client) -> int:
    """Tasks in flight: two per worker thread, so that none waits for the client."""
    try:
        threads = int(sum(client.nthreads().values()))
    except OSError as exc:
        raise EngineError(f"{_scheduler(client)}: the Dask scheduler went away: {exc}") from exc
    return max(4, 2 * threads)


def _scheduler(client: Client) -> str:
    return str(getattr(client.scheduler, "address", "Dask"))


def _take(
    client: Client,
    batch: str,
    task: Task,
    future: Future[list[UnitResult]],
    out_dir: str | None,
) -> Iterator[UnitResult]:
    """One task's results, once: as computed, or, if it kept killing workers, its images run
    again one by one."""
    try:
        results = future.result()
    except KilledWorker:
        results = list(_retry_alone(client, batch, task))
    except (OSError, CancelledError) as exc:
        raise EngineError(f"{_scheduler(client)}: the Dask cluster went away: {exc}") from exc
    finally:
        future.release()
    for result in results:
        yield _written(result, out_dir)


def _retry_alone(client: Client, batch: str, task: Task) -> Iterator[UnitResult]:
    """Each image (or frame) of a task that killed its workers, once more, alone."""
    singles: Sequence[Task] = [[u] for u in task] if isinstance(task, list) else task.split()
    for single in singles:
        future = client.submit(run_task, batch, single, key=f"{batch}-retry-{uuid.uuid4().hex}")
        try:
            yield from future.result()
        except KilledWorker:
            if isinstance(single, list):
                yield UnitResult.failed(single[0], _DIED)
            else:
                frame = single.start if single.stop == single.start + 1 else None
                yield UnitResult(single.source, frame, error=f"{single.where()}: {_DIED}")
        finally:
            future.release()


def _written(result: UnitResult, out_dir: str | None) -> UnitResult:
    """A result whose annotated image came back: written here, and dropped from it."""
    if result.annotated is None or out_dir is None:
        return result
    name, data = result.annotated
    try:
        write_annotated(Path(out_dir) / name, data)
    except PosekitError as exc:
        return UnitResult(result.source, result.frame, error=str(exc))
    return replace(result, annotated=None)
