"""The ``posekit`` command: every subcommand, exit status, output format and failure path."""

from __future__ import annotations

import csv
import io
import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

import posekit
from data_synth.dataset import read_truth, write_dataset
from data_synth.render import render_scene
from posekit.draw import axis_endpoints
from posekit.records import CSV_COLUMNS, DETECTION_SCHEMA, read_jsonl
from tests.conftest import (
    CAM2WORLD,
    CAMERA,
    ON_BODY,
    board,
    body_scene,
    imread,
    render_layout,
    scene,
    tag_spec,
    warped_marker,
)

COMMANDS = ("detect", "annotate", "synth", "eval", "demo")


def run(*args: str | Path, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "posekit_cli", *map(str, args)],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=300,
    )


def records(text: str) -> list[dict]:
    return list(read_jsonl(io.StringIO(text)))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Six rendered 1280x720 images with 1-4 tags each, their camera and truth."""
    folder = tmp_path_factory.mktemp("synth")
    write_dataset(out=folder, preset="standard", scenes=6, seed=21)
    return folder


def test_version_and_help_for_every_command() -> None:
    version = run("--version")
    assert version.returncode == 0 and version.stdout.strip() == f"posekit {posekit.__version__}"
    top = run("--help")
    assert top.returncode == 0 and all(c in top.stdout for c in COMMANDS)
    for command in COMMANDS:
        done = run(command, "--help")
        assert done.returncode == 0, command
        assert "example" in done.stdout and f"posekit {command}" in done.stdout, command
    bare = run()
    assert bare.returncode == 2 and "usage" in bare.stderr


def test_detect_writes_one_record_per_detection_in_input_order(
    dataset: Path, tmp_path: Path
) -> None:
    out = tmp_path / "poses.jsonl"
    done = run(
        "detect",
        dataset / "images",
        "--camera",
        dataset / "camera.yaml",
        "--tag-size",
        "0.16",
        "--out",
        out,
        "--workers",
        "1",
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout == ""
    summary = done.stderr.strip().splitlines()[-1]
    truth = read_truth(dataset)
    n_tags = sum(len(t.tags) for t in truth)
    assert summary.startswith(f"posekit detect: 6 images, {n_tags} tags, 0 failed")
    found = records(out.read_text())
    assert len(found) == n_tags
    assert [Path(r["image"]).name for r in found] == [
        Path(t.image).name for t in truth for _ in t.tags
    ]
    by_key = {(Path(t.image).name, tag.id): tag for t in truth for tag in t.tags}
    for record in found:
        assert record["schema"] == DETECTION_SCHEMA and record["frame"] is None
        tag = by_key[(Path(record["image"]).name, record["id"])]
        assert np.abs(np.array(record["corners"]) - tag.corners).max() < 0.3
        pose = record["pose"]
        assert np.linalg.norm(np.array(pose["tag2cam"]["t"]) - tag.t) < 0.01 * np.linalg.norm(tag.t)
        assert pose["pnp_agreement_deg"] < 1e-9
        np.testing.assert_allclose(
            posekit.Orientation.from_abdfgh(pose["abdfgh"]).as_matrix(),
            pose["tag2cam"]["R"],
            atol=1e-9,
        )
    again = run(
        "detect",
        dataset / "images",
        "--camera",
        dataset / "camera.yaml",
        "--tag-size",
        "0.16",
        "--out",
        out,
    )
    assert again.returncode == 2 and "--force" in again.stderr


def test_two_workers_give_the_same_records_in_the_same_order(dataset: Path) -> None:
    outputs = []
    for workers in ("1", "2"):
        done = run(
            "detect",
            dataset / "images",
            "--camera",
            dataset / "camera.yaml",
            "--tag-size",
            "0.16",
            "--workers",
            workers,
            "--quiet",
        )
        assert done.returncode == 0 and done.stderr == "", done.stderr
        outputs.append(done.stdout)
    assert outputs[0] == outputs[1] and len(records(outputs[0])) > 6


def test_csv_has_a_header_and_the_jsonl_content(dataset: Path) -> None:
    image = sorted((dataset / "images").iterdir())[0]
    args = (image, "--camera", dataset / "camera.yaml", "--tag-size", "0.16", "--quiet")
    as_csv = run("detect", *args, "--format", "csv")
    as_jsonl = run("detect", *args)
    assert as_csv.returncode == 0 and as_jsonl.returncode == 0
    rows = list(csv.DictReader(io.StringIO(as_csv.stdout)))
    assert list(rows[0]) == CSV_COLUMNS
    jsonl = records(as_jsonl.stdout)
    assert len(rows) == len(jsonl) > 0
    for row, record in zip(rows, jsonl, strict=True):
        assert int(row["id"]) == record["id"] and row["frame"] == ""
        assert float(row["c2y"]) == record["corners"][2][1]
        assert float(row["tz"]) == record["pose"]["tag2cam"]["t"][2]
        assert float(row["h"]) == record["pose"]["abdfgh"][5]
        assert float(row["cam_psi_deg"]) == record["pose"]["camera_in_tag"]["psi_deg"]


def test_a_corrupt_image_among_good_ones_fails_alone(dataset: Path, tmp_path: Path) -> None:
    folder = tmp_path / "mixed"
    shutil.copytree(dataset / "images", folder)
    good = sorted(folder.iterdir())
    data = good[2].read_bytes()
    (folder / "truncated.png").write_bytes(data[: len(data) // 3])
    (folder / "text.png").write_text("not an image")
    (folder / "empty.jpg").write_bytes(b"")
    cv2.imwrite(str(folder / "small.png"), np.full((240, 320), 128, np.uint8))
    out = tmp_path / "poses.jsonl"
    done = run(
        "detect",
        folder,
        "--camera",
        dataset / "camera.yaml",
        "--tag-size",
        "0.16",
        "--out",
        out,
        "--workers",
        "2",
    )
    assert done.returncode == 1
    assert "Traceback" not in done.stderr
    # libpng writes its own "libpng error: ..." to the workers' stderr, unbuffered, so a
    # piece of it may land at the start of one of our lines: split on our prefix instead.
    warnings = ["warning:" + w for w in done.stderr.split("warning:")[1:]]
    assert len(warnings) == 4
    for name in ("truncated.png", "text.png", "empty.jpg", "small.png"):
        assert sum(name in w for w in warnings) == 1, name
    assert any("320x240" in w and "1280x720" in w for w in warnings)
    assert "10 images" in done.stderr and "4 failed" in done.stderr
    images = {Path(r["image"]).name for r in records(out.read_text())}
    assert images == {p.name for p in good}


@pytest.mark.parametrize(
    ("extra", "expected"),
    [
        (("--camera", "camera.yaml", "--fov", "70"), "got both"),
        (("--camera", "missing.yaml"), "missing.yaml"),
        (("--camera", "bad.yaml"), "bad.yaml"),
        (("--camera", "camera.yaml", "--sizes", "sizes.yaml"), "sizes.yaml"),
        (("--sharpening", "sharp"), "Expected sharpening to be 'auto' or an amount"),
    ],
)
def test_configuration_errors_exit_2_with_one_line(
    dataset: Path, tmp_path: Path, extra: tuple[str, ...], expected: str
) -> None:
    shutil.copy(dataset / "camera.yaml", tmp_path / "camera.yaml")
    (tmp_path / "bad.yaml").write_text("camera_matrix: [1, 2, 3]\n")
    (tmp_path / "sizes.yaml").write_text("7: big\n")
    done = run("detect", dataset / "images", "--tag-size", "0.16", *extra, cwd=tmp_path)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in done.stderr, done.stderr
    assert expected in lines[0]


def test_without_a_camera_records_carry_corners_and_no_pose(dataset: Path) -> None:
    image = sorted((dataset / "images").iterdir())[0]
    done = run("detect", image, "--tag-size", "0.16")
    assert done.returncode == 0, done.stderr
    found = records(done.stdout)
    truth = read_truth(dataset)[0]
    assert len(found) == len(truth.tags) > 0
    assert all(r["pose"] is None and r["tag_size"] is None for r in found)
    for record in found:
        tag = next(t for t in truth.tags if t.id == record["id"])
        assert np.abs(np.array(record["corners"]) - tag.corners).max() < 0.5


def test_no_inputs_exit_2(dataset: Path, tmp_path: Path) -> None:
    done = run("detect", tmp_path, "--camera", dataset / "camera.yaml", "--tag-size", "0.16")
    assert done.returncode == 2 and "No input images" in done.stderr
    missing = run(
        "detect",
        tmp_path / "nothing.png",
        "--camera",
        dataset / "camera.yaml",
        "--tag-size",
        "0.16",
    )
    assert missing.returncode == 1 and "nothing.png: no such image file" in missing.stderr


def test_fov_camera_warns_and_fits_each_image_size(dataset: Path, tmp_path: Path) -> None:
    """--fov used to take the size of the first file: a corrupt first file stopped the run and
    images of another size failed. Now each image gets a camera for its own size."""
    image = sorted((dataset / "images").iterdir())[0]
    half = tmp_path / "b_half.png"
    cv2.imwrite(str(half), cv2.resize(imread(image), (640, 360), interpolation=cv2.INTER_AREA))
    (tmp_path / "a_corrupt.png").write_text("not an image")
    shutil.copy(image, tmp_path / "c_full.png")
    done = run("detect", tmp_path, "--fov", "70", "--tag-size", "0.16", "--workers", "1")
    assert done.returncode == 1, done.stderr
    assert "approximate" in done.stderr and "a_corrupt.png" in done.stderr
    found = records(done.stdout)
    by_image = {Path(r["image"]).name: r for r in found}
    assert set(by_image) == {"b_half.png", "c_full.png"}
    assert all(r["pose"] is not None for r in found)
    # The same tags at half the pixels, under the same field of view: the same distances.
    full = [r for r in found if r["image"].endswith("c_full.png")]
    small = [r for r in found if r["image"].endswith("b_half.png")]
    for a in full:
        b = next(r for r in small if r["id"] == a["id"])
        assert abs(a["pose"]["distance"] - b["pose"]["distance"]) < 0.03 * a["pose"]["distance"]


def test_sizes_file_sets_size_per_id(dataset: Path, tmp_path: Path) -> None:
    image = sorted((dataset / "images").iterdir())[0]
    first = records(
        run(
            "detect", image, "--camera", dataset / "camera.yaml", "--tag-size", "0.16", "--quiet"
        ).stdout
    )
    marker = first[0]["id"]
    (tmp_path / "sizes.json").write_text(json.dumps({f"tag36h11:{marker}": 0.32}))
    sized = records(
        run(
            "detect",
            image,
            "--camera",
            dataset / "camera.yaml",
            "--tag-size",
            "0.16",
            "--sizes",
            tmp_path / "sizes.json",
            "--quiet",
        ).stdout
    )
    assert sized[0]["tag_size"] == 0.32
    assert sized[0]["pose"]["distance"] == pytest.approx(2 * first[0]["pose"]["distance"])


def test_video_frames_are_numbered(dataset: Path, tmp_path: Path) -> None:
    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter.fourcc(*"MJPG"), 10, (1280, 720))
    if not writer.isOpened():
        pytest.skip("this OpenCV build cannot write MJPG AVI files")
    images = sorted((dataset / "images").iterdir())
    for path in images:
        writer.write(imread(path))
    writer.release()
    done = run(
        "detect",
        video,
        "--every",
        "2",
        "--camera",
        dataset / "camera.yaml",
        "--tag-size",
        "0.16",
        "--quiet",
    )
    assert done.returncode == 0, done.stderr
    found = records(done.stdout)
    assert sorted({r["frame"] for r in found}) == [0, 2, 4]
    truth = read_truth(dataset)
    for frame in (0, 2, 4):
        ids = sorted(r["id"] for r in found if r["frame"] == frame)
        assert ids == sorted(t.id for t in truth[frame].tags)


def test_annotate_writes_images_under_their_relative_paths(dataset: Path, tmp_path: Path) -> None:
    source = tmp_path / "in"
    (source / "sub").mkdir(parents=True)
    images = sorted((dataset / "images").iterdir())
    shutil.copy(images[0], source / images[0].name)
    shutil.copy(images[1], source / "sub" / images[1].name)
    out = tmp_path / "out"
    done = run(
        "annotate",
        source,
        "--recursive",
        "--camera",
        dataset / "camera.yaml",
        "--tag-size",
        "0.16",
        "--out-dir",
        out,
    )
    assert done.returncode == 0, done.stderr
    assert (out / images[0].name).is_file() and (out / "sub" / images[1].name).is_file()
    assert len(records((out / "poses.jsonl").read_text())) > 0
    again = run(
        "annotate",
        source,
        "--camera",
        dataset / "camera.yaml",
        "--tag-size",
        "0.16",
        "--out-dir",
        out,
    )
    assert again.returncode == 2 and "--force" in again.stderr


def test_annotated_axes_lie_where_the_pose_projects_them(tmp_path: Path) -> None:
    spec, image, _ = scene(tag_spec(distance=0.9, tilt_deg=(35.0, 30.0), spin_deg=20.0))
    cv2.imwrite(str(tmp_path / "in.png"), image)
    camera = spec.camera_model()
    camera.to_file(tmp_path / "camera.yaml")
    done = run(
        "annotate",
        tmp_path / "in.png",
        "--camera",
        tmp_path / "camera.yaml",
        "--tag-size",
        "0.16",
        "--out-dir",
        tmp_path / "out",
        "--quiet",
    )
    assert done.returncode == 0, done.stderr
    drawn = imread(tmp_path / "out" / "in.png").astype(int)
    (record,) = records((tmp_path / "out" / "poses.jsonl").read_text())
    pose = record["pose"]["tag2cam"]
    tag2cam = posekit.Transform(np.array(pose["R"]), np.array(pose["t"]))
    ends = axis_endpoints(tag2cam, camera, 0.08)
    for axis, color in enumerate(((0, 0, 255), (0, 255, 0), (255, 0, 0))):
        start, end = ends[0], ends[axis + 1]
        assert np.linalg.norm(end - start) > 20
        for fraction in np.linspace(0.3, 0.8, 6):
            x, y = np.round(start + fraction * (end - start)).astype(int)
            assert np.abs(drawn[y, x] - color).max() < 80, (axis, fraction, drawn[y, x])
        # Beside the line (4 px across it) the image is not the axis colour.
        normal = np.array([-(end - start)[1], (end - start)[0]]) / np.linalg.norm(end - start)
        x, y = np.round(start + 0.55 * (end - start) + 6 * normal).astype(int)
        assert np.abs(drawn[y, x] - color).max() > 80
    x0, y0 = np.round(np.array(record["corners"][0])).astype(int)
    assert np.abs(drawn[y0, x0] - (255, 0, 255)).max() < 80  # the corner-0 mark


def test_demo_prints_its_summary_and_leaves_annotated_images(tmp_path: Path) -> None:
    done = run("demo", "--out-dir", tmp_path / "demo", "--scenes", "3")
    assert done.returncode == 0, done.stderr
    assert "apriltag  all" in done.stdout and "annotated images" in done.stdout
    annotated = sorted((tmp_path / "demo" / "annotated").glob("*.png"))
    assert len(annotated) == 3
    assert (tmp_path / "demo" / "report" / "report.json").is_file()
    again = run("demo", "--out-dir", tmp_path / "demo", "--scenes", "3")
    assert again.returncode == 2 and "--force" in again.stderr


def test_detect_library_call_matches_the_command(dataset: Path) -> None:
    image = sorted((dataset / "images").iterdir())[0]
    camera = posekit.Camera.from_file(dataset / "camera.yaml")
    library = posekit.detect(str(image), camera=camera, tag_size=0.16)
    command = records(
        run(
            "detect", image, "--camera", dataset / "camera.yaml", "--tag-size", "0.16", "--quiet"
        ).stdout
    )
    assert [d.id for d in library] == [r["id"] for r in command]
    for det, record in zip(library, command, strict=True):
        np.testing.assert_allclose(det.corners, record["corners"], atol=1e-6)


def test_render_helper_is_deterministic() -> None:
    spec, image, _ = scene(tag_spec())
    assert np.array_equal(render_scene(spec)[0], image)


def test_layout_adds_one_camera_record_per_image_and_world_axes(tmp_path: Path) -> None:

    layout = board()
    image, camera = render_layout(layout)
    cv2.imwrite(str(tmp_path / "wall.png"), image)
    camera.to_file(tmp_path / "camera.yaml")
    (tmp_path / "layout.json").write_text(json.dumps(layout.as_dict()))
    args = (
        tmp_path / "wall.png",
        "--camera",
        tmp_path / "camera.yaml",
        "--tag-size",
        "0.16",
        "--layout",
        tmp_path / "layout.json",
        "--quiet",
    )
    done = run("detect", *args)
    assert done.returncode == 0, done.stderr
    found = records(done.stdout)
    cameras = [r for r in found if r["schema"] == "posekit.camera/1"]
    assert len(cameras) == 1 and len(found) == 7
    (cam,) = cameras
    assert np.linalg.norm(np.array(cam["cam2world"]["t"]) - CAM2WORLD.t) < 0.003
    assert len(cam["tags_used"]) == 6 and cam["tags_dropped"] == []
    assert all(0 < s < 0.05 for s in cam["rotation_sigma_deg"])
    as_csv = run("detect", *args, "--format", "csv")
    assert as_csv.returncode == 2 and "--format jsonl" in as_csv.stderr
    drawn = run("annotate", *args, "--out-dir", tmp_path / "out")
    assert drawn.returncode == 0, drawn.stderr
    picture = imread(tmp_path / "out" / "wall.png").astype(int)
    ends = axis_endpoints(CAM2WORLD.inv(), camera, 1.5 * 0.16)
    for axis, color in enumerate(((0, 0, 255), (0, 255, 0))):  # world x, y (z looks at us)
        x, y = np.round(ends[0] + 0.7 * (ends[axis + 1] - ends[0])).astype(int)
        assert np.abs(picture[y, x] - color).max() < 80, (axis, picture[y, x])


def test_layout_bodies_add_one_body_record_per_image(tmp_path: Path) -> None:
    """A layout that declares only a body (with its shape): one posekit.body/1 record with the
    body's orientation, as body_orientation gives it."""
    from data_synth.render import render_scene
    from data_synth.spec import SceneSpec, TagSpec, as_mat3, as_vec3

    body2cam, _, camera = body_scene((20.0, 25.0, 10.0), 4)
    specs = []
    for i, point in ON_BODY.items():
        tag2cam = body2cam * posekit.Transform(np.eye(3), np.array(point) - [0.25, 0.25, 0.0])
        specs.append(TagSpec("tag36h11", i, 0.16, as_mat3(tag2cam.R), as_vec3(tag2cam.t)))
    spec = SceneSpec(1280, 720, CAMERA, tuple(specs), seed=4, blur_sigma=0.8, noise_sigma=3.0)
    image, _ = render_scene(spec)
    cv2.imwrite(str(tmp_path / "arm.png"), image)
    camera.to_file(tmp_path / "camera.yaml")
    body = {"name": "arm", "origin": 0, "nose": 1, "side": 2, "points": ON_BODY}
    (tmp_path / "layout.yaml").write_text(yaml.safe_dump({"bodies": [body]}))
    done = run(
        "detect",
        tmp_path / "arm.png",
        "--camera",
        tmp_path / "camera.yaml",
        "--tag-size",
        "0.16",
        "--layout",
        tmp_path / "layout.yaml",
        "--quiet",
    )
    assert done.returncode == 0, done.stderr
    found = records(done.stdout)
    bodies = [r for r in found if r["schema"] == "posekit.body/1"]
    assert len(bodies) == 1 and len(found) == 4  # three detections, no world tag: no camera
    (record,) = bodies
    assert record["body"] == "arm" and record["shape_fitted"] is True
    error = np.degrees(posekit.angle_between(np.array(record["R"]), body2cam.R))
    assert error < 0.1


def test_output_mistakes_are_one_line_and_leave_nothing_behind(
    dataset: Path, tmp_path: Path
) -> None:
    """An output under a file, and a usage error after --out, used to give a traceback or an
    empty output file that blocked the rerun."""
    blocker = tmp_path / "afile"
    blocker.write_text("x")
    camera = ("--camera", dataset / "camera.yaml", "--tag-size", "0.16")
    under = run("detect", dataset / "images", *camera, "--out", blocker / "sub" / "o.jsonl")
    assert under.returncode == 2 and "Traceback" not in under.stderr
    assert len(under.stderr.strip().splitlines()) == 1 and "sub/o.jsonl" in under.stderr
    out = tmp_path / "poses.jsonl"
    for extra in (
        ("--every", "0"),
        ("--workers", "0"),
        ("--family", "nope"),
        ("--aruco-corners", "apriltag"),  # the apriltag backend's
    ):
        bad = run("detect", dataset / "images", *camera, "--out", out, *extra)
        assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1, bad.stderr
        assert not out.exists(), extra
    exists = run("detect", dataset / "images", *camera, "--out", blocker)
    assert exists.returncode == 2 and "--force" in exists.stderr


def test_the_output_suffix_chooses_the_format(dataset: Path, tmp_path: Path) -> None:
    """--out poses.csv used to write JSON Lines silently."""
    camera = ("--camera", dataset / "camera.yaml", "--tag-size", "0.16")
    out = tmp_path / "poses.csv"
    done = run("detect", dataset / "images", *camera, "--out", out)
    assert done.returncode == 0, done.stderr
    rows = list(csv.DictReader(out.open()))
    assert rows and list(rows[0]) == CSV_COLUMNS
    clash = run(
        "detect", dataset / "images", *camera, "--out", tmp_path / "p.csv", "--format", "jsonl"
    )
    assert clash.returncode == 2 and "p.csv" in clash.stderr


def test_a_closed_pipe_ends_quietly(dataset: Path) -> None:
    """`posekit detect ... | head -1` used to end in a BrokenPipeError traceback."""
    # The folder 12 times: 72 images, about 400 kB of records, more than a pipe holds (64 KiB
    # on Linux), so the command is still writing when the reader closes, however slowly the
    # reader gets there (6 images' 33 kB could all be written first on a loaded machine).
    command = [sys.executable, "-m", "posekit_cli", "detect", *[str(dataset / "images")] * 12]
    command += ["--camera", str(dataset / "camera.yaml"), "--tag-size", "0.16", "--workers", "1"]
    producer = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert producer.stdout is not None and producer.stderr is not None
    first = producer.stdout.readline()
    producer.stdout.close()  # what head does after its line
    stderr = producer.stderr.read().decode()
    assert producer.wait(timeout=120) == 141
    assert json.loads(first)["schema"] == DETECTION_SCHEMA
    assert "Traceback" not in stderr and "BrokenPipe" not in stderr, stderr


def test_bad_images_fail_by_name_and_the_rest_are_written(dataset: Path, tmp_path: Path) -> None:
    """A truncated JPEG used to give 0 tags and exit 0; a PNG declaring 100000 x 100000 pixels
    let a cv2.error out of load_image; a 1x1 image at any decimation crashed the C library."""
    import struct
    import zlib

    folder = tmp_path / "bad"
    folder.mkdir()
    good = sorted((dataset / "images").iterdir())[:2]
    for image in good:
        shutil.copy(image, folder / image.name)
    _, jpeg = cv2.imencode(".jpg", imread(good[0]))
    (folder / "truncated.jpg").write_bytes(jpeg.tobytes()[: jpeg.size // 2])

    def chunk(kind: bytes, data: bytes) -> bytes:
        crc = struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
        return struct.pack(">I", len(data)) + kind + data + crc

    header = struct.pack(">IIBBBBB", 100000, 100000, 8, 0, 0, 0, 0)
    huge = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(b"\0" * 64))
    (folder / "huge.png").write_bytes(huge + chunk(b"IEND", b""))
    cv2.imwrite(str(folder / "tiny.png"), np.zeros((1, 1), np.uint8))
    out = tmp_path / "poses.jsonl"
    done = run("detect", folder, "--tag-size", "0.16", "--decimate", "400", "--out", out)
    assert done.returncode == 1 and "Traceback" not in done.stderr, done.stderr
    warnings = ["warning:" + w for w in done.stderr.split("warning:")[1:]]
    assert len(warnings) == 2
    assert any("truncated.jpg" in w and "truncated JPEG" in w for w in warnings)
    assert any("huge.png" in w and "more pixels than OpenCV decodes" in w for w in warnings)
    assert {Path(r["image"]).name for r in records(out.read_text())} == {p.name for p in good}
    assert "5 images" in done.stderr


def test_keep_misread_keeps_a_finer_marker_decoded_as_a_weak_family(tmp_path: Path) -> None:
    """tag36h11 tags that OpenCV's DICT_4X4_1000 decodes: refused by default, kept with
    ``--keep-misread``."""
    rng = np.random.default_rng(5)
    tags = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    opencv = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_1000))
    folder = tmp_path / "images"
    folder.mkdir()
    for marker_id in range(200):
        image = warped_marker(rng, tags, marker_id, rng.uniform(20, 60))
        ids = opencv.detectMarkers(image)[1]
        if ids is not None and len(ids):
            cv2.imwrite(str(folder / f"tag{marker_id}.png"), image)
    written = len(list(folder.iterdir()))
    args = ("detect", folder, "--family", "DICT_4X4_1000", "--backend", "aruco", "--workers", "1")
    default, kept = run(*args), run(*args, "--keep-misread")
    assert default.returncode == 0 and kept.returncode == 0, default.stderr + kept.stderr
    assert written >= 2
    assert len(records(kept.stdout)) == written and records(default.stdout) == []
