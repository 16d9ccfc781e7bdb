"""The Dask engine: the same records as the local engine, exactly once, whatever dies.

Clusters here are real: a ``LocalCluster`` of worker processes on loopback, and the
``dask scheduler`` / ``dask worker`` commands started as a user starts them. Workers are
killed with SIGKILL.
"""

from __future__ import annotations

import contextlib
import csv
import inspect
import io
import json
import logging
import math
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace

import cv2
import pytest

from posekit.batch import DetectorConfig, detect_files
from posekit.camera import Camera
from posekit.engines import run_batch
from posekit.inputs import expand_inputs
from tests.conftest import Killer, imread, per_image, rendered_with_big_image

pytest.importorskip("distributed", reason="the Dask engine needs posekit[dask]")
import distributed
from distributed import Client
from distributed.core import Status

from posekit.engines.cluster import _ClosingHeartbeat, start_client

pytestmark = pytest.mark.skipif(
    not Path("/proc/self/fd").is_dir(), reason="finds worker processes through Linux's /proc"
)

DASK = Path(sys.executable).with_name("dask")


@pytest.fixture(scope="module")
def folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """12 rendered images, a large slow one, a corrupt one, and a 30-frame video."""
    data = tmp_path_factory.mktemp("cluster")
    rendered_with_big_image(data, 12, 5)
    images = sorted(p for p in (data / "images").iterdir() if not p.stem.endswith("_big"))
    (data / "images" / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\nnot really")
    video = cv2.VideoWriter(
        str(data / "clip.mp4"), cv2.VideoWriter.fourcc(*"mp4v"), 30.0, (1280, 720)
    )
    for i in range(30):
        video.write(imread(images[i % len(images)]))
    video.release()
    return data


@pytest.fixture(scope="module")
def client() -> Iterator[Client]:
    with (
        distributed.LocalCluster(
            n_workers=2,
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address=":0",
        ) as cluster,
        distributed.Client(cluster) as client,
    ):
        yield client


def config(folder: Path) -> DetectorConfig:
    return DetectorConfig(camera=Camera.from_file(folder / "camera.yaml"), tag_size=0.16)


def inputs(folder: Path) -> list[str]:
    return [str(folder / "images"), str(folder / "clip.mp4"), str(folder / "missing.png")]


def posekit(*args: str, cwd: Path | None = None, env: dict[str, str] | None = None):
    return subprocess.Popen(
        [sys.executable, "-m", "posekit_cli", *args],
        stderr=subprocess.PIPE,
        text=True,
        cwd=cwd,
        env=None if env is None else {**os.environ, **env},
    )


def finish(process: subprocess.Popen[str]) -> tuple[int, str]:
    _, stderr = process.communicate(timeout=300)
    assert "Traceback" not in stderr, stderr
    return process.returncode, stderr


@pytest.mark.parametrize("fmt", ["jsonl", "csv"])
def test_dask_writes_what_local_writes_byte_for_byte(
    folder: Path, client: Client, tmp_path: Path, monkeypatch, fmt: str
) -> None:
    """Images, a video in several frame ranges (every 3rd frame), a corrupt and a missing
    input: the same bytes as the local engine, the same failures named."""
    monkeypatch.setattr("posekit.engines.cluster.VIDEO_TASK_FRAMES", 4)
    outputs, failures = [], []
    for name, engine in (("local", {"workers": 1}), ("dask", {"executor": client})):
        out = tmp_path / f"{name}.{fmt}"
        summary = detect_files(
            inputs=inputs(folder), config=config(folder), out=out, every=3, quiet=True, **engine
        )
        outputs.append(out.read_bytes())
        failures.append(summary.failures)
    assert outputs[0] == outputs[1]
    assert failures[0] == failures[1] and len(failures[0]) == 3  # big, broken, missing
    assert outputs[0].count(b"clip.mp4") >= 10  # frames 0, 3, ..., 27 of the video


def test_run_batch_takes_a_client_or_its_executor(folder: Path, client: Client):
    items = expand_inputs([str(folder / "images")])
    local = list(run_batch(items, config(folder)))
    assert list(run_batch(items, config(folder), executor=client)) == local
    assert list(run_batch(items, config(folder), executor=client.get_executor())) == local
    assert sum(len(r.records) for r in local) > 20


def test_video_ranges_read_every_frame_once(folder: Path, client, monkeypatch) -> None:
    """Frame ranges of 4 kept frames, every 2nd frame: each frame 0, 2, ..., 28 once, in
    order, read by the workers (seeking by frame index)."""
    from posekit.engines.cluster import iter_tasks
    from posekit.inputs import FrameRange

    monkeypatch.setattr("posekit.engines.cluster.VIDEO_TASK_FRAMES", 4)
    tasks = list(iter_tasks([(str(folder / "clip.mp4"), "clip.mp4")], every=2))
    assert all(isinstance(t, FrameRange) for t in tasks) and len(tasks) == 4
    assert isinstance(tasks[-1], FrameRange) and tasks[-1].stop is None  # reads to the end
    results = list(run_batch([(str(folder / "clip.mp4"), "clip.mp4")], config(folder), every=2))
    frames = [r.frame for r in results]
    assert frames == list(range(0, 30, 2))
    on_dask = run_batch(
        [(str(folder / "clip.mp4"), "clip.mp4")], config(folder), every=2, executor=client
    )
    assert list(on_dask) == results


@contextlib.contextmanager
def dask_commands(home: Path, *worker_options: str) -> Iterator[str]:
    """A scheduler and a worker started with the ``dask`` command, in a folder of their own
    (they see none of the test's relative paths); the scheduler's address."""
    home.mkdir()
    info = home / "scheduler.json"
    scheduler = subprocess.Popen(
        [str(DASK), "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard"]
        + ["--scheduler-file", str(info)],
        cwd=home,
        stderr=subprocess.DEVNULL,
    )
    worker = None
    try:
        deadline = time.monotonic() + 60
        while not info.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        worker = subprocess.Popen(
            [str(DASK), "worker", "--scheduler-file", str(info), "--no-dashboard"]
            + ["--local-directory", str(home), *worker_options],
            cwd=home,
            stderr=subprocess.DEVNULL,
        )
        address = json.loads(info.read_text())["address"]
        with distributed.Client(address, timeout=30) as probe:
            probe.wait_for_workers(1, timeout=60)
        yield address
    finally:
        for process in (worker, scheduler):
            if process is not None:
                process.terminate()
                process.wait(timeout=30)


def test_ship_bytes_serves_workers_that_cannot_see_the_files(folder: Path, tmp_path: Path):
    """Relative input paths the worker cannot resolve: every image fails by name without
    --ship-bytes; with it, the records and the annotated images are the local engine's. The
    worker runs two threads: each builds its own detector."""
    with dask_commands(tmp_path / "cluster", "--nthreads", "2") as address:
        ship_bytes(folder, tmp_path, address)


def ship_bytes(folder: Path, tmp_path: Path, dask_commands: str) -> None:
    work = tmp_path / "work"
    shutil.copytree(folder / "images", work / "images")
    shutil.copy(folder / "camera.yaml", work / "camera.yaml")
    common = ["images", "--camera", "camera.yaml", "--tag-size", "0.16", "--quiet"]
    code, _ = finish(posekit("detect", *common, "--out", "local.jsonl", "--workers", "1", cwd=work))
    assert code == 1  # broken.png, and the big image is not the camera's size
    blind = posekit(
        "detect", *common, "--out", "blind.jsonl", "--scheduler", dask_commands, cwd=work
    )
    code, stderr = finish(blind)
    assert code == 1 and (work / "blind.jsonl").read_text() == ""
    assert stderr.count("no such image file") == 14, stderr  # every file
    shipped = posekit(
        "detect",
        *common,
        "--out",
        "shipped.jsonl",
        "--scheduler",
        dask_commands,
        "--ship-bytes",
        cwd=work,
    )
    code, stderr = finish(shipped)
    assert code == 1 and stderr.count("warning:") == 2, stderr  # broken, and big (not 720p)
    assert (work / "shipped.jsonl").read_bytes() == (work / "local.jsonl").read_bytes()

    engines = {"local": ["--workers", "1"], "dask": ["--scheduler", dask_commands, "--ship-bytes"]}
    for name, extra in engines.items():
        finish(posekit("annotate", *common, "--out-dir", name, *extra, cwd=work))
    local = sorted(p.relative_to(work / "local") for p in (work / "local").rglob("*.png"))
    assert len(local) == 12
    for relative in local:
        assert (work / "dask" / relative).read_bytes() == (work / "local" / relative).read_bytes()
    assert (work / "dask" / "poses.jsonl").read_bytes() == (
        work / "local" / "poses.jsonl"
    ).read_bytes()


def _killed_run_args(folder: Path) -> list[str]:
    images = str(folder / "images" / "*_0*.png")
    return ["detect", images, "--quiet", "--engine", "dask", "--workers", "3"]


@pytest.fixture(scope="module")
def clean_run(folder: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The records of the killed-worker test's run with no worker killed, made once."""
    out = tmp_path_factory.mktemp("clean") / "clean.jsonl"
    code, stderr = finish(posekit(*_killed_run_args(folder), "--out", str(out)))
    assert code == 0, stderr
    return out


@pytest.mark.parametrize(
    ("allowed_failures", "kills", "named"),
    [(3, 1, False), (0, 1, False), (0, 2, True)],
    ids=["dask-reruns", "retried-alone", "named-failure"],
)
def test_a_killed_dask_worker_loses_and_duplicates_nothing(
    folder: Path,
    clean_run: Path,
    tmp_path: Path,
    allowed_failures: int,
    kills: int,
    named: bool,
) -> None:
    """A LocalCluster of three workers, one SIGKILLed while it reads the large image. Dask
    re-runs the task on another worker; a task that reached ``allowed-failures`` is run image
    by image; an image that kills its worker then too is named (exit 1), nothing else lost,
    nothing duplicated."""
    common = _killed_run_args(folder)
    big = next((folder / "images").glob("*_big.png"))
    env = {"DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES": str(allowed_failures)}
    started = posekit(*common, "--out", str(tmp_path / "killed.jsonl"), env=env)
    killer = Killer(started.pid, big, kills)
    killer.start()
    code, stderr = finish(started)
    killer.stop.set()
    killer.join()
    assert killer.killed == kills
    clean = clean_run.read_text()
    expected = per_image(clean_run)
    assert big.name in expected and len(expected) == 13
    if not named:
        assert code == 0, stderr
        assert (tmp_path / "killed.jsonl").read_text() == clean
    else:
        assert code == 1, stderr
        assert [line for line in stderr.splitlines() if "warning:" in line] == [
            f"warning: {big}: the worker processing it died (killed, out of memory or "
            "crashed), also when retried alone"
        ]
        del expected[big.name]
        assert per_image(tmp_path / "killed.jsonl") == expected


def _filter_names(dask_worker: distributed.Worker) -> list[str]:
    return [type(f).__name__ for f in logging.getLogger("distributed.worker").filters]


def test_a_closing_workers_cut_off_heartbeat_stays_off_standard_error() -> None:
    """The heartbeat a worker has in flight when it closes fails, and Dask logs that as an
    error with a traceback (1 run in 20 of the killed-worker test above). The workers of
    posekit's own LocalCluster drop that one record while closing, and nothing else."""
    source = inspect.getsource(distributed.Worker.heartbeat)
    assert 'logger.exception("Failed to communicate with scheduler during heartbeat.")' in source
    with start_client(workers=2) as started:
        assert set(map(tuple, started.run(_filter_names).values())) == {("_ClosingHeartbeat",)}

    def record(message: str) -> logging.LogRecord:
        return logging.LogRecord("distributed.worker", logging.ERROR, "", 0, message, None, None)

    cut_off = record("Failed to communicate with scheduler during heartbeat.")
    other = record("Worker stream died during communication")
    worker = SimpleNamespace(status=Status.running)
    quiet = _ClosingHeartbeat(worker)  # type: ignore[arg-type]
    assert quiet.filter(cut_off) and quiet.filter(other)
    for status in (Status.closing, Status.closing_gracefully, Status.closed):
        worker.status = status
        assert not quiet.filter(cut_off) and quiet.filter(other)


def test_a_worker_of_another_posekit_version_is_refused(folder: Path, tmp_path: Path) -> None:
    """Tasks name posekit's functions: a worker with another version would run other code.
    The batch stops before any task, in one line naming both versions."""
    (tmp_path / "other_version.py").write_text("import posekit\nposekit.__version__ = '0.0.1'\n")
    options = ("--nthreads", "1", "--preload", str(tmp_path / "other_version.py"))
    with dask_commands(tmp_path / "cluster", *options) as address:
        out = tmp_path / "none.jsonl"
        done = subprocess.run(
            [sys.executable, "-m", "posekit_cli", "detect", str(folder / "images"), "--out"]
            + [str(out), "--scheduler", address],
            capture_output=True,
            text=True,
            timeout=120,
        )
    assert done.returncode == 2, done.stderr
    assert len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert "cannot set up posekit" in done.stderr and "got 0.0.1" in done.stderr, done.stderr
    assert "Traceback" not in done.stderr


def test_parquet_holds_the_csv_columns_typed(folder: Path, tmp_path: Path) -> None:
    """--format parquet: the CSV's rows and columns; integers, booleans and strings typed,
    nulls where CSV cells are empty."""
    pq = pytest.importorskip("pyarrow.parquet", reason="Parquet needs posekit[parquet]")
    images = str(folder / "images")
    for suffix in ("csv", "parquet"):
        finish(
            posekit(
                "detect",
                images,
                "--camera",
                str(folder / "camera.yaml"),
                "--tag-size",
                "0.16",
                "--quiet",
                "--out",
                str(tmp_path / f"out.{suffix}"),
            )
        )
    rows = list(csv.DictReader(io.StringIO((tmp_path / "out.csv").read_text())))
    table = pq.read_table(tmp_path / "out.parquet")
    assert table.column_names == list(rows[0]) and table.num_rows == len(rows) > 20
    assert str(table.schema.field("id").type) == "int64"
    assert str(table.schema.field("refined").type) == "bool"
    assert str(table.schema.field("image").type) == "string"
    for row, stored in zip(rows, table.to_pylist(), strict=True):
        for column, text in row.items():
            value = stored[column]
            if text == "":
                assert value is None, column
            elif isinstance(value, bool):
                assert str(value) == text, column
            elif isinstance(value, float):
                assert math.isclose(value, float(text), rel_tol=0, abs_tol=0), column
            else:
                assert str(value) == text, column


def test_engine_errors_are_one_line(folder: Path, tmp_path: Path) -> None:
    """No Dask installed, an unreachable scheduler, --ship-bytes without Dask: one line each,
    exit 2, no output file."""
    out = tmp_path / "none.jsonl"
    images = str(folder / "images")
    blocked = subprocess.run(
        [
            sys.executable,
            "-c",
            "import sys; sys.modules['distributed'] = None; "
            "from posekit_cli.main import main; sys.exit(main(sys.argv[1:]))",
            "detect",
            images,
            "--engine",
            "dask",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    cases = [blocked]
    for extra in (["--scheduler", "tcp://127.0.0.1:9"], ["--ship-bytes"]):
        cases.append(
            subprocess.run(
                [sys.executable, "-m", "posekit_cli", "detect", images, "--out", str(out), *extra],
                capture_output=True,
                text=True,
                timeout=120,
            )
        )
    messages = [case.stderr.strip() for case in cases]
    assert [case.returncode for case in cases] == [2, 2, 2], messages
    assert all(len(m.splitlines()) == 1 and "Traceback" not in m for m in messages), messages
    assert "pip install 'posekit[dask]'" in messages[0]
    assert "tcp://127.0.0.1:9: cannot connect to a Dask scheduler" in messages[1]
    assert "--ship-bytes applies to --engine dask only" in messages[2]
    assert not out.exists()
