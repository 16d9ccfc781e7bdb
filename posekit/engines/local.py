"""The local engine: one worker in the calling process, or a pool of worker processes.

Each worker builds its :class:`~posekit.pipeline.Pipeline` once (``init_worker``) and
processes chunks of consecutive images. Results come back in input order whatever the worker
count, with a bounded number of chunks in flight, so memory stays flat over long runs.

A pool worker that dies (killed, out of memory, a crash in a C library) breaks the pool.
:func:`run_batch` then starts a fresh pool and retries each image that was in flight once, alone;
an image whose retry kills its worker again is named as a failed input, and the batch goes on.
On glibc a worker keeps freed memory for the next image (:func:`keep_freed_memory`).
"""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import sys
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import Executor, Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any

import cv2

from posekit.detect import Detector
from posekit.errors import EngineError
from posekit.inputs import Unit, iter_units, prefetch
from posekit.pipeline import DetectorConfig, Pipeline, UnitResult
from posekit.validation import check_int

__all__ = [
    "CHUNK",
    "InlineExecutor",
    "as_client",
    "init_worker",
    "keep_freed_memory",
    "process_chunk",
    "run_batch",
]

#: Images per task: their tags are refined in one fit. Four images of four tags saved about
#: 0.5 ms per image against one (bench/pipeline.py's images); two cost 0.6 ms more than four,
#: six and eight no less.
CHUNK = 4

#: What a dead pool worker leaves behind in the results of its tasks.
_DIED = "the worker processing it died (killed, out of memory or crashed), also when retried alone"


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

#: The pipeline of this process's worker, set by ``init_worker`` (a pool initializer's state).
_PIPELINE: list[Pipeline] = []

#: glibc ``mallopt`` parameters and the values a batch worker sets (bytes).
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_TRIM_THRESHOLD = 32 << 20
_MMAP_THRESHOLD = 16 << 20


def keep_freed_memory(ignore: Iterable[str] = ()) -> bool:
    """On glibc, keep freed memory in the heap for the next image instead of handing it back.

    By default glibc returns the top of the heap to the kernel whenever more than about twice
    the largest recent allocation is free, and serves large arrays by ``mmap``. A worker's
    per-image arrays (the decoded image, the detector's buffers, the edge fit's arrays) then
    come back as fresh pages that fault in one by one: about 430 page faults and 0.6 ms per
    image in bench/pipeline.py. With these thresholds the worker keeps up to 32 MiB freed for
    reuse; its memory stays flat. Left alone where the user tunes malloc
    (``MALLOC_*_`` variables, ``GLIBC_TUNABLES``; those named in ``ignore`` aside, such as
    the one a Dask nanny sets for every worker) and off glibc. Returns whether it was set.
    """
    skip = set(ignore)
    if not sys.platform.startswith("linux") or any(
        (key.startswith("MALLOC_") or key == "GLIBC_TUNABLES") and key not in skip
        for key in os.environ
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


def init_worker(
    config: DetectorConfig, annotate_dir: str | None, detector: Detector | None = None
) -> None:
    """Set up this process as a batch worker: one OpenCV thread, malloc tuned, its pipeline
    (around ``detector`` when one was already built from ``config``)."""
    cv2.setNumThreads(1)
    keep_freed_memory()
    _PIPELINE[:] = [Pipeline(config, annotate_dir, detector)]


def process_chunk(units: Sequence[Unit]) -> list[UnitResult]:
    """A task: consecutive images through this worker's pipeline (``init_worker`` first)."""
    return _PIPELINE[0].process(units)


# Caller side ---------------------------------------------------------------------------------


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
    context.set_forkserver_preload(["posekit.engines.local"])
    return context


def _chunks(units: Iterable[Unit], size: int) -> Iterator[list[Unit]]:
    chunk: list[Unit] = []
    for unit in units:
        chunk.append(unit)
        if len(chunk) == size:
            yield chunk
            chunk = []
    if chunk:
        yield chunk


class _Pool:
    """A process pool that can be replaced by a fresh one when a worker dies."""

    def __init__(self, workers: int, config: DetectorConfig, annotate_dir: str | None) -> None:
        self._args = (workers, config, annotate_dir)
        self.executor = self._start()

    def _start(self) -> ProcessPoolExecutor:
        workers, config, annotate_dir = self._args
        return ProcessPoolExecutor(
            max_workers=workers,
            mp_context=_worker_context(),
            initializer=init_worker,
            initargs=(config, annotate_dir),
        )

    def restart(self) -> None:
        self.executor.shutdown(wait=True, cancel_futures=True)
        self.executor = self._start()

    def shutdown(self) -> None:
        self.executor.shutdown(wait=True, cancel_futures=True)


def _finished(future: Future[list[UnitResult]]) -> list[UnitResult] | None:
    """A task's results if it completed, None if it was lost with a dead worker."""
    if future.done() and not future.cancelled() and future.exception() is None:
        return future.result()
    return None


def _retry_alone(pool: _Pool, chunk: Sequence[Unit]) -> Iterator[UnitResult]:
    """Each image of a chunk a dead worker took with it, once more, alone."""
    for unit in chunk:
        try:
            yield from pool.executor.submit(process_chunk, [unit]).result()
        except BrokenProcessPool:
            yield UnitResult.failed(unit, _DIED)
            pool.restart()


def as_client(executor: Any) -> Any:
    """The Dask client behind ``executor`` (a ``distributed.Client`` or the executor its
    ``get_executor()`` returns), or None for any other executor."""
    module = type(executor).__module__
    if not module.startswith("distributed"):
        return None
    if hasattr(executor, "submit") and hasattr(executor, "register_plugin"):
        return executor
    client = getattr(executor, "_client", None)
    if client is None:
        raise EngineError(f"Expected a distributed.Client or its executor, got {type(executor)}.")
    return client


def check_batch(config: DetectorConfig, *, workers: int = 1, every: int = 1) -> Detector:
    """The detector a configuration builds, or a :class:`~posekit.errors.PosekitError` for a
    configuration no worker could use.

    Builds the detector once in the calling process, so that a bad family, size or backend
    option is one clear error here rather than a failure in every worker.
    """
    check_int(workers, "workers", 1)
    check_int(every, "every", 1)
    return config.build()


def run_batch(
    items: Iterable[tuple[str, str]],
    config: DetectorConfig,
    *,
    workers: int = 1,
    every: int = 1,
    annotate_dir: str | Path | None = None,
    executor: Executor | Any | None = None,
) -> Iterator[UnitResult]:
    """Process inputs in order: one result per image or video frame.

    Parameters
    ----------
    items : iterable of (path, output name)
        As :func:`posekit.inputs.expand_inputs` gives them.
    config : DetectorConfig
        Checked when this is called (:func:`check_batch`), before anything is iterated: a
        bad one raises before any worker starts.
    workers : int
        1 runs in the calling process; more run in a process pool, each worker building its
        pipeline once. A pool worker that dies is replaced; the images it held are retried
        once each, alone, and an image that kills its worker again fails by name.
    every : int
        For videos, every ``every``-th frame.
    annotate_dir : path, optional
        Write each image annotated under this folder.
    executor : concurrent.futures.Executor or distributed.Client, optional
        Run the tasks here instead; its workers must have run :func:`init_worker`. A broken
        executor of the caller's is not replaced. A Dask ``distributed.Client`` (or the
        executor of its ``get_executor()``) runs the batch on its cluster instead
        (:func:`posekit.engines.cluster.run_on_dask`, which sets up its workers itself).

    Returns
    -------
    iterator of UnitResult
        In input order.

    Notes
    -----
    On glibc a worker raises malloc's trim and mmap thresholds, so that freed memory is reused
    rather than faulted in afresh for every image (:func:`keep_freed_memory`); the in-process
    worker does so in the calling process.
    """
    client = as_client(executor) if executor is not None else None
    if client is not None:
        from posekit.engines import dask_engine

        results: Iterator[UnitResult] = dask_engine().run_on_dask(
            items, config, client, every=every, annotate_dir=annotate_dir
        )
        return results
    detector = check_batch(config, workers=workers, every=every)
    out_dir = None if annotate_dir is None else str(annotate_dir)
    return _results(items, config, workers, every, out_dir, executor, detector)


def _results(
    items: Iterable[tuple[str, str]],
    config: DetectorConfig,
    workers: int,
    every: int,
    out_dir: str | None,
    executor: Executor | None,
    detector: Detector,
) -> Iterator[UnitResult]:
    """:func:`run_batch`'s work, started by the first ``next``: workers start only then."""
    pool: _Pool | None = None
    if executor is None:
        if workers == 1:
            init_worker(config, out_dir, detector)  # the checked detector, not a second one
            executor = InlineExecutor()
        else:
            pool = _Pool(workers, config, out_dir)
    window = max(2, 2 * workers)  # chunks in flight
    pending: deque[tuple[list[Unit], Future[list[UnitResult]]]] = deque()

    def submit(chunk: list[Unit]) -> Future[list[UnitResult]]:
        if pool is None:
            return executor.submit(process_chunk, chunk)  # type: ignore[union-attr]
        try:
            return pool.executor.submit(process_chunk, chunk)
        except BrokenProcessPool as exc:  # a worker died since the last result: retried below
            lost: Future[list[UnitResult]] = Future()
            lost.set_exception(exc)
            return lost

    def drain(keep: int) -> Iterator[UnitResult]:
        while len(pending) > keep:
            chunk, future = pending.popleft()
            try:
                yield from future.result()
            except BrokenProcessPool:
                if pool is None:
                    raise
                # Tasks that finished before the worker died keep their results; the others
                # are retried image by image in a fresh pool, in input order.
                held = [(chunk, None)] + [(c, _finished(f)) for c, f in pending]
                pending.clear()
                pool.restart()
                for lost, results in held:
                    yield from results if results is not None else _retry_alone(pool, lost)

    try:
        units = iter_units(items, every=every)
        if isinstance(executor, InlineExecutor):
            units = prefetch(units)  # decode the next frames while this one is detected
        for chunk in _chunks(units, CHUNK):
            pending.append((chunk, submit(chunk)))
            yield from drain(window - 1)
        yield from drain(0)
    finally:
        if pool is not None:
            pool.shutdown()
