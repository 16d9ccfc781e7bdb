"""Engines: a pool worker killed for real loses no image and duplicates none."""

from __future__ import annotations

import io
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from data_synth.dataset import write_dataset
from posekit.records import read_jsonl
from tests.conftest import imread

pytestmark = pytest.mark.skipif(
    not Path("/proc/self/fd").is_dir(), reason="finds worker processes through Linux's /proc"
)


def descendants(pid: int) -> list[int]:
    """Every process below ``pid`` (the fork server and its pool workers among them)."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        children.setdefault(int(fields[1]), []).append(int(entry.name))
    out, todo = [], [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            out.append(child)
            todo.append(child)
    return out


def holding(pid: int, target: Path) -> bool:
    """Whether process ``pid`` has ``target`` open."""
    try:
        return any(os.readlink(fd) == str(target) for fd in Path(f"/proc/{pid}/fd").iterdir())
    except OSError:
        return False


class Killer(threading.Thread):
    """SIGKILLs any process under ``root`` that opens ``target``, up to ``times`` times."""

    def __init__(self, root: int, target: Path, times: int) -> None:
        super().__init__(daemon=True)
        self.root, self.target, self.times = root, target.resolve(), times
        self.killed = 0
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set() and self.killed < self.times:
            for pid in descendants(self.root):
                if holding(pid, self.target):
                    os.kill(pid, signal.SIGKILL)
                    self.killed += 1
                    while holding(pid, self.target):
                        time.sleep(0.001)
                    break
            time.sleep(0.0005)


@pytest.fixture(scope="module")
def folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """24 rendered images, and a large one among them that takes a while to decode."""
    data = tmp_path_factory.mktemp("engines")
    write_dataset(out=data, preset="standard", scenes=24, seed=3)
    images = sorted((data / "images").iterdir())
    big = cv2.resize(imread(images[0], cv2.IMREAD_GRAYSCALE), None, fx=3, fy=3)
    noise = np.random.default_rng(0).integers(0, 12, size=tuple(big.shape), dtype=np.uint8)
    cv2.imwrite(str(data / "images" / f"{images[9].stem}_big.png"), cv2.add(big, noise))
    return data


def detect(folder: Path, out: Path) -> subprocess.Popen[str]:
    """posekit detect with two workers and no camera (corners only: any image size)."""
    return subprocess.Popen(
        [sys.executable, "-m", "posekit_cli", "detect", str(folder / "images")]
        + ["--workers", "2", "--out", str(out), "--quiet"],
        stderr=subprocess.PIPE,
        text=True,
    )


def per_image(out: Path) -> dict[str, list[tuple[int, tuple[float, ...]]]]:
    found: dict[str, list[tuple[int, tuple[float, ...]]]] = {}
    for record in read_jsonl(io.StringIO(out.read_text())):
        corners = tuple(np.ravel(record["corners"]).tolist())
        found.setdefault(Path(record["image"]).name, []).append((record["id"], corners))
    return found


@pytest.mark.parametrize("kills", [1, 2])
def test_a_killed_worker_loses_and_duplicates_nothing(
    folder: Path, tmp_path: Path, kills: int
) -> None:
    """Killed once on an image, its worker is replaced and every image is written once, as
    in a clean run. Killed again when the image is retried alone, that image is named as a
    failure (exit 1) and every other image's records are still written."""
    clean = tmp_path / "clean.jsonl"
    done = detect(folder, clean)
    assert done.wait(timeout=300) == 0, done.stderr.read() if done.stderr else ""
    big = next((folder / "images").glob("*_big.png"))

    out = tmp_path / "killed.jsonl"
    started = detect(folder, out)
    killer = Killer(started.pid, big, kills)
    killer.start()
    _, stderr = started.communicate(timeout=300)
    killer.stop.set()
    killer.join()
    assert killer.killed == kills
    assert "Traceback" not in stderr and "BrokenProcessPool" not in stderr, stderr
    expected = per_image(clean)
    assert big.name in expected and len(expected) == 25
    if kills == 1:
        assert started.returncode == 0, stderr
        assert out.read_text() == clean.read_text()
    else:
        assert started.returncode == 1, stderr
        assert [line for line in stderr.splitlines() if "warning:" in line] == [
            f"warning: {big}: the worker processing it died (killed, out of memory or "
            "crashed), also when retried alone"
        ]
        del expected[big.name]
        assert per_image(out) == expected  # the same records, in the same order, once each


def test_a_bad_configuration_fails_before_any_worker_starts(folder: Path, tmp_path: Path) -> None:
    """A bad --family with the default pool used to give an initializer traceback and
    BrokenProcessPool (exit 1); now it is one line, exit 2, and no output file."""
    out = tmp_path / "none.jsonl"
    for extra in (["--family", "tag99h1"], ["--tag-size", "0"], ["--every", "0"]):
        done = subprocess.run(
            [sys.executable, "-m", "posekit_cli", "detect", str(folder / "images"), "--out"]
            + [str(out), "--workers", "2", *extra],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert done.returncode == 2, (extra, done.stderr)
        assert len(done.stderr.strip().splitlines()) == 1, (extra, done.stderr)
        assert "Traceback" not in done.stderr and not out.exists(), extra
    shutil.rmtree(tmp_path, ignore_errors=True)


def test_run_batch_checks_when_called_and_starts_nothing_until_iterated() -> None:
    from posekit.engines.local import run_batch
    from posekit.errors import InvalidInputError
    from posekit.pipeline import DetectorConfig

    with pytest.raises(InvalidInputError, match="tag99h1"):
        run_batch([("x.png", "x.png")], DetectorConfig(families=("tag99h1",)), workers=2)
    before = set(descendants(os.getpid()))  # a fork server of an earlier test may live on
    results = run_batch([("missing.png", "missing.png")], DetectorConfig(), workers=2)
    assert set(descendants(os.getpid())) == before  # no pool yet
    (only,) = list(results)
    assert only.error is not None and "missing.png" in only.error
