"""posekit.Tracker and ``posekit track``: pose ambiguity resolved over rendered sequences."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from data_synth.dataset import read_truth, write_sequence
from data_synth.evaluate import match_detections
from posekit import Camera, Detector, Tracker
from posekit.errors import InvalidInputError
from posekit.image import load_image
from posekit.inputs import read_live
from posekit_cli.main import main

FPS = 30.0


def _detections(folder: Path) -> tuple[list, list]:
    truth = read_truth(folder)
    camera = Camera.from_file(folder / "camera.yaml")
    detector = Detector(["tag36h11"], camera=camera, tag_size=0.16)
    return truth, [detector.detect(load_image(folder / e.image)) for e in truth]


def _wrong(truth: list, outputs: list, start: int = 10) -> int:
    count = 0
    for entry, found in zip(truth, outputs, strict=True):
        if entry.frame >= start:
            count += sum(m.flipped for m in match_detections(found, list(entry.tags))[0])
    return count


def _bgr(image: Any) -> Any:
    """A frame as a video writer takes it: three channels."""
    return image if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)


def _video(folder: Path, path: Path, fps: float = FPS) -> int:
    truth = read_truth(folder)
    first = _bgr(load_image(folder / truth[0].image))
    size = (first.shape[1], first.shape[0])
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"mp4v"), fps, size)
    for entry in truth:
        writer.write(_bgr(load_image(folder / entry.image)))
    writer.release()
    return len(truth)


@pytest.fixture(scope="module")
def drift(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list, list]:
    folder = tmp_path_factory.mktemp("drift")
    write_sequence(out=folder, kind="drift", frames=150, seed=1)
    truth, outputs = _detections(folder)
    return folder, truth, outputs


def test_the_per_frame_choice_flips_and_the_tracker_does_not(drift) -> None:
    _folder, truth, outputs = drift
    tracker = Tracker()
    tracked = [
        tracker.update(found, e.frame / FPS) for found, e in zip(outputs, truth, strict=True)
    ]
    single, mine = _wrong(truth, outputs), _wrong(truth, tracked)
    assert single >= 10  # the far, near-frontal tag: the frame's own choice flips
    assert mine <= single / 3
    # Every sighting is kept, and each says how it was chosen.
    assert [len(t) for t in tracked] == [len(f) for f in outputs]
    assert all(d.pose is not None and d.pose.resolved_by == "track" for t in tracked for d in t)


def test_a_tracker_without_its_history_is_the_per_frame_choice(drift) -> None:
    # The vote is what fixes the flips: a window of one sighting is the frame's own choice.
    _folder, truth, outputs = drift
    with pytest.raises(InvalidInputError, match="window"):
        Tracker(window=1)
    tracker = Tracker(max_gap_s=0.0)  # every sighting starts a new track
    tracked = [
        tracker.update(found, e.frame / FPS) for found, e in zip(outputs, truth, strict=True)
    ]
    for mine, theirs in zip(tracked, outputs, strict=True):
        for a, b in zip(mine, theirs, strict=True):
            assert a.pose is not None and b.pose is not None and b.pose.alternative is not None
            if b.pose.alternative.reprojection_error >= b.pose.reprojection_error:
                assert np.array_equal(a.pose.tag2cam.R, b.pose.tag2cam.R)


def test_a_tag_that_leaves_and_comes_back_starts_a_new_track(tmp_path: Path) -> None:
    write_sequence(out=tmp_path, kind="reenter", frames=40, seed=2)
    truth, outputs = _detections(tmp_path)
    seen = [bool(f) for f in outputs]
    assert seen[0] and seen[-1] and not all(seen)  # it left the view and came back
    tracker = Tracker(max_gap_s=0.2)
    tracked = [
        tracker.update(found, e.frame / FPS) for found, e in zip(outputs, truth, strict=True)
    ]
    assert _wrong(truth, tracked, start=0) == 0
    assert [len(t) for t in tracked] == [len(f) for f in outputs]
    # The track restarted: after the gap, the history holds only the sightings since.
    after = sum(seen[seen.index(False) :])
    assert len(tracker._tracks[("tag36h11", 7)].times) == min(after, tracker.window)


def test_time_must_go_forward() -> None:
    tracker = Tracker()
    tracker.update([], 1.0)
    with pytest.raises(InvalidInputError, match="in order"):
        tracker.update([], 0.5)
    with pytest.raises(InvalidInputError, match="time_s"):
        tracker.update([], float("nan"))


def test_smoothing_lowers_the_jitter_of_a_static_tag(tmp_path: Path) -> None:
    write_sequence(out=tmp_path, kind="static", frames=90, seed=3)
    truth, outputs = _detections(tmp_path)

    def spread(smooth: float | None) -> float:
        tracker = Tracker(smooth=smooth)
        angles = []
        for found, entry in zip(outputs, truth, strict=True):
            (det,) = tracker.update(found, entry.frame / FPS)
            if entry.frame >= 30:
                assert det.pose is not None
                angles.append(cv2.Rodrigues(entry.tags[0].R.T @ det.pose.tag2cam.R)[0].ravel())
        return float(np.std(np.array(angles), axis=0).max())

    assert spread(1.0) < spread(None) / 2


def test_track_writes_times_and_an_annotated_video(drift, tmp_path: Path) -> None:
    folder, _truth, _outputs = drift
    video = tmp_path / "drift.mp4"
    frames = _video(folder, video)
    out = tmp_path / "tracked.jsonl"
    code = main(
        [
            "track", str(video), "--camera", str(folder / "camera.yaml"), "--tag-size", "0.16",
            "--out", str(out), "--annotate", str(tmp_path / "ann"), "--quiet",
        ]
    )  # fmt: skip
    assert code == 0
    records = [json.loads(line) for line in out.read_text().splitlines()]
    assert [r["frame"] for r in records] == list(range(frames))
    assert [r["time_s"] for r in records] == pytest.approx(np.arange(frames) / FPS, abs=1e-6)
    assert {r["pose"]["resolved_by"] for r in records} == {"track"}
    written = cv2.VideoCapture(str(tmp_path / "ann" / "drift.mp4"))
    assert written.get(cv2.CAP_PROP_FPS) == pytest.approx(FPS)
    assert int(written.get(cv2.CAP_PROP_FRAME_COUNT)) == frames


def test_a_live_source_is_read_through_videocapture(drift, tmp_path: Path) -> None:
    folder, _truth, _outputs = drift
    video = tmp_path / "drift.mp4"
    _video(folder, video)
    units = list(read_live(str(video), max_frames=12))
    assert [u.frame for u in units] == list(range(12))
    assert [u.time_s for u in units] == pytest.approx(np.arange(12) / FPS, abs=1e-6)
    # The CLI takes a stream URL as a live source, with --max-frames.
    out = tmp_path / "live.jsonl"
    url = video.resolve().as_uri()
    args = ["track", url, "--camera", str(folder / "camera.yaml"), "--tag-size", "0.16"]
    assert main([*args, "--out", str(out), "--max-frames", "20", "--quiet"]) == 0
    records = [json.loads(line) for line in out.read_text().splitlines()]
    assert [r["frame"] for r in records] == list(range(20))
    assert {r["image"] for r in records} == {url}


def test_annotate_writes_a_video_as_a_video_unless_asked_for_frames(drift, tmp_path) -> None:
    folder, _truth, _outputs = drift
    video = tmp_path / "clip.mp4"
    frames = _video(folder, video, fps=15.0)
    args = ["annotate", str(video), "--camera", str(folder / "camera.yaml"), "--tag-size", "0.16"]
    assert main([*args, "--out-dir", str(tmp_path / "a"), "--every", "3", "--quiet"]) == 0
    written = cv2.VideoCapture(str(tmp_path / "a" / "clip.mp4"))
    assert written.get(cv2.CAP_PROP_FPS) == pytest.approx(5.0)
    assert int(written.get(cv2.CAP_PROP_FRAME_COUNT)) == len(range(0, frames, 3))
    assert main([*args, "--out-dir", str(tmp_path / "b"), "--frames", "--every", "50"]) == 0
    assert sorted(p.name for p in (tmp_path / "b" / "clip").iterdir()) == [
        f"frame_{i:06d}.png" for i in range(0, frames, 50)
    ]


def test_track_mistakes_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["track", "0", "1", "--fov", "70", "--tag-size", "0.1"]) == 2
    assert "live source on its own" in capsys.readouterr().err
    assert main(["track", str(tmp_path), "--fps", "0", "--fov", "70"]) == 2
    assert "--fps" in capsys.readouterr().err
    missing = tmp_path / "missing.mp4"
    assert main(["track", str(missing), "--fov", "70", "--tag-size", "0.1", "--quiet"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert [line for line in err if "--fov" not in line] == [
        f"warning: {missing}: not a readable video."
    ]
