"""posekit.Tracker and ``posekit track``: pose ambiguity resolved over rendered sequences."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

import posekit
import posekit.batch
import posekit.inputs
from data_synth.dataset import read_truth, write_sequence
from data_synth.evaluate import match_detections
from posekit import Camera, Detector, Tracker
from posekit.errors import InvalidInputError
from posekit.image import load_image
from posekit.inputs import read_live
from posekit.orientation import angle_between
from posekit.track import LAG_S, track_sequence
from posekit_cli.main import main
from tests.conftest import pose_of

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


def _costly(truth: list, outputs: list, cost_deg: float, start: int = 10) -> int:
    """Flipped poses whose rotation error exceeds the other solution's by over ``cost_deg``."""
    count = 0
    for entry, found in zip(truth, outputs, strict=True):
        if entry.frame >= start:
            found_matches = match_detections(found, list(entry.tags))[0]
            count += sum(m.flipped and m.flip_cost_deg > cost_deg for m in found_matches)
    return count


def _rotations(frames: list) -> list:
    return [[pose_of(d).tag2cam.R.tolist() for d in frame] for frame in frames]


def test_a_held_frame_is_resolved_with_later_sightings(drift) -> None:
    _folder, truth, outputs = drift
    tracker = Tracker(lag_s=LAG_S)
    released = []
    for k, (found, entry) in enumerate(zip(outputs, truth, strict=True)):
        ready = tracker.push(found, entry.frame / FPS, item=k)
        # A frame comes out once LAG_S of later frames are in, not before.
        assert all(r.time_s <= entry.frame / FPS - LAG_S + 1e-9 for r in ready)
        released += ready
    released += tracker.flush()
    assert [r.item for r in released] == list(range(len(truth)))  # each once, in order
    tracked = [r.detections for r in released]
    again = track_sequence(
        [(e.frame / FPS, f) for f, e in zip(outputs, truth, strict=True)], lag_s=LAG_S
    )
    assert _rotations(again) == _rotations(tracked)
    # The frame's own choice makes mirror errors of several degrees; held for later
    # sightings, what is left wrong costs under 2 deg (two solutions either side of the
    # truth, nearly as far from it).
    assert _costly(truth, outputs, 2.0) >= 10
    assert _costly(truth, tracked, 2.0) == 0
    assert _wrong(truth, tracked) <= _wrong(truth, outputs) / 3
    # Without a lag, push gives each frame back at once, as update does.
    now, later = Tracker(), Tracker(lag_s=0.0)
    for found, entry in zip(outputs[:30], truth[:30], strict=True):
        (frame,) = later.push(found, entry.frame / FPS)
        assert _rotations([frame.detections]) == _rotations([now.update(found, entry.frame / FPS)])


def _favouring_the_wrong_side(det: posekit.Detection, entry: Any) -> posekit.Detection:
    """The detection as a run of biased corners gives it: the flipped solution written, with
    the lower of the two reprojection errors (the evidence of the frame, turned round)."""
    (match,) = match_detections([det], list(entry.tags))[0]
    pose = pose_of(det)
    if not match.flipped:
        pose = pose.choose(True, "single")
        pose = replace(pose, solutions=pose.solutions[::-1])  # IPPE's best first too
    assert pose.alternative is not None
    low, high = sorted([pose.reprojection_error, pose.alternative.reprojection_error])
    worse = replace(pose.alternative, reprojection_error=high)
    return replace(det, pose=replace(pose, reprojection_error=low, alternative=worse))


def test_a_run_of_frames_favouring_the_wrong_side_is_outvoted_by_the_motion(drift) -> None:
    # 40 frames (1.3 s) whose corners favour the flipped solution, each as strongly as the
    # frame's own corners favoured its better one: the evidence-weighted curve alone
    # followed much of the run (16 of the 40 tracked wrong, measured with the revote off).
    # The sightings voting again for their tilt nearer the curve let the motion of the tag
    # around the run decide.
    _folder, truth, outputs = drift
    run = range(50, 90)
    biased = [
        [_favouring_the_wrong_side(d, e) for d in found] if e.frame in run else found
        for found, e in zip(outputs, truth, strict=True)
    ]
    in_run = [(e, f) for e, f in zip(truth, biased, strict=True) if e.frame in run]
    # Every frame of the run but where its two solutions are near twins (one, frame 61:
    # 1.2 and 2.2 deg off the truth) favours the wrong one.
    assert _wrong([e for e, _f in in_run], [f for _e, f in in_run], start=0) >= len(run) - 2
    tracked = track_sequence(
        [(e.frame / FPS, f) for f, e in zip(biased, truth, strict=True)], lag_s=LAG_S
    )
    tracked_run = [t for t, e in zip(tracked, truth, strict=True) if e.frame in run]
    assert _wrong([e for e, _f in in_run], tracked_run, start=0) <= 3
    assert _wrong(truth, tracked) <= 5


def test_a_camera_solved_from_one_layout_tag_follows_the_track(drift, tmp_path: Path) -> None:
    # One layout tag: the camera solved from it alone takes the tag's own (often flipped)
    # choice, so the tag stays resolved_by "single" and the track resolves it; the camera
    # record is then solved again from the tracked solution.
    folder, truth, outputs = drift
    layout = tmp_path / "one.yaml"
    layout.write_text(
        "family: tag36h11\nsize: 0.16\ntags:\n"
        "  - {id: 7, center: [0, 0, 0], quat_xyzw: [0, 0, 0, 1]}\n"
    )
    camera, one = Camera.from_file(folder / "camera.yaml"), posekit.Layout.from_file(layout)
    location = posekit.locate_camera(outputs[15], camera, one)
    alone, _location = posekit.resolve_with_layout(outputs[15], location, one)
    assert [pose_of(d).resolved_by for d in alone] == ["single"]
    out = tmp_path / "tracked.jsonl"
    args = ["track", str(folder / "images"), "--camera", str(folder / "camera.yaml")]
    assert main([*args, "--layout", str(layout), "--out", str(out), "--quiet"]) == 0
    records = [json.loads(line) for line in out.read_text().splitlines()]
    tags = [r for r in records if r["schema"] == "posekit.detection/1"]
    cameras = [r for r in records if r["schema"] == "posekit.camera/1"]
    assert len(tags) == len(cameras) == len(truth)
    assert {r["pose"]["resolved_by"] for r in tags} == {"track"}
    off_single = off_tracked = 0
    for entry, tag, cam, found in zip(truth, tags, cameras, outputs, strict=True):
        cam2world = np.array(cam["cam2world"]["R"])
        tag2cam = np.array(tag["pose"]["tag2cam"]["R"])
        # The camera is the tracked tag pose's, whichever solution the track took.
        assert np.degrees(angle_between(cam2world, tag2cam.T)) < 0.5
        true_cam2world = entry.tags[0].R.T
        single = pose_of(found[0]).tag2cam.R.T
        off_tracked += int(np.degrees(angle_between(cam2world, true_cam2world)) > 5.0)
        off_single += int(np.degrees(angle_between(single, true_cam2world)) > 5.0)
    assert off_single >= 5 and off_tracked == 0  # 7 single frames off, measured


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


class _Camera:
    """A live source as ``cv2.VideoCapture`` gives it: frames with the timestamps (ms) a
    camera reports, here seconds since boot, with one frame missing its own."""

    def __init__(self, source: Any) -> None:
        self.stamps_ms = [5_000_000.0, 5_000_033.0, 0.0, 5_000_100.0, 5_000_133.0]
        self.read_count = 0

    def isOpened(self) -> bool:  # noqa: N802 (OpenCV's name)
        return True

    def read(self) -> tuple[bool, np.ndarray | None]:
        if self.read_count == len(self.stamps_ms):
            return False, None
        self.read_count += 1
        return True, np.zeros((8, 8, 3), np.uint8)

    def get(self, prop: int) -> float:
        assert prop == cv2.CAP_PROP_POS_MSEC
        return self.stamps_ms[self.read_count - 1]

    def release(self) -> None:
        pass


def test_a_live_sources_times_go_forward_on_one_clock(monkeypatch: pytest.MonkeyPatch) -> None:
    # Seconds since the first frame by the camera's own clock; the frame without a
    # timestamp gets this machine's time since the one before, not the time since opening
    # (which went back 5000 s and stopped the tracker).
    monkeypatch.setattr(cv2, "VideoCapture", _Camera)
    times = [float(u.time_s or 0.0) for u in read_live("0")]
    assert times[:2] == pytest.approx([0.0, 0.033]) and times[3:] == pytest.approx([0.1, 0.133])
    assert times[1] <= times[2] <= times[3]
    tracker = Tracker()
    for t in times:
        tracker.update([], t)  # in order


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


def test_a_bad_frame_in_a_folder_keeps_the_others_times(drift, tmp_path: Path) -> None:
    folder, _truth, _outputs = drift
    frames = tmp_path / "frames"
    frames.mkdir()
    names = sorted(p.name for p in (folder / "images").iterdir())[:6]
    for name in names:
        (frames / name).write_bytes((folder / "images" / name).read_bytes())
    (frames / names[2]).write_bytes(b"not a png")
    out = tmp_path / "t.jsonl"
    args = ["track", str(frames), "--camera", str(folder / "camera.yaml"), "--fps", "10"]
    assert main([*args, "--out", str(out), "--quiet"]) == 1  # one input failed
    records = [json.loads(line) for line in out.read_text().splitlines()]
    assert [Path(r["image"]).name for r in records] == names[:2] + names[3:]
    assert [r["time_s"] for r in records] == pytest.approx([0.0, 0.1, 0.3, 0.4, 0.5])


def test_a_folder_written_to_while_it_is_tracked_is_listed_once(
    drift, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # A camera writing frames into the folder being tracked: a frame that lands after the
    # folder was listed is left for the next run, not given a time of 0 among later frames.
    folder, _truth, _outputs = drift
    frames = tmp_path / "frames"
    frames.mkdir()
    names = sorted(p.name for p in (folder / "images").iterdir())[:5]
    for name in names[:4]:
        (frames / name).write_bytes((folder / "images" / name).read_bytes())
    listed = posekit.inputs.expand_inputs

    def listing_then_a_frame_lands(*args: Any, **kwargs: Any) -> list[tuple[str, str]]:
        items = listed(*args, **kwargs)
        (frames / names[4]).write_bytes((folder / "images" / names[4]).read_bytes())
        return items

    monkeypatch.setattr(posekit.batch, "expand_inputs", listing_then_a_frame_lands)
    out = tmp_path / "t.jsonl"
    args = ["track", str(frames), "--camera", str(folder / "camera.yaml"), "--fps", "10"]
    assert main([*args, "--out", str(out), "--quiet"]) == 0
    records = [json.loads(line) for line in out.read_text().splitlines()]
    assert [Path(r["image"]).name for r in records] == names[:4]
    assert [r["time_s"] for r in records] == pytest.approx([0.0, 0.1, 0.2, 0.3])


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
