"""Engines: a pool worker killed for real loses no image and duplicates none."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import Killer, descendants, per_image, rendered_with_big_image

pytestmark = pytest.mark.skipif(
    not Path("/proc/self/fd").is_dir(), reason="finds worker processes through Linux's /proc"
)


@pytest.fixture(scope="module")
def folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """24 rendered images, and a large one among them that takes a while to decode."""
    data = tmp_path_factory.mktemp("engines")
    rendered_with_big_image(data, 24, 9)
    return data


def detect(folder: Path, out: Path) -> subprocess.Popen[str]:
    """posekit detect with two workers and no camera (corners only: any image size)."""
    return subprocess.Popen(
        [sys.executable, "-m", "posekit_cli", "detect", str(folder / "images")]
        + ["--workers", "2", "--out", str(out), "--quiet"],
        stderr=subprocess.PIPE,
        text=True,
    )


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
