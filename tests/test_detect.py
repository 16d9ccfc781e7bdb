"""Detection and pose against rendered ground truth: conventions, both backends, both IPPE
solutions, the a,b,d,f,g,h agreement with solvePnP, input handling and thread safety."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
import pytest

import posekit
from data_synth.render import TagTruth
from data_synth.spec import CameraSpec, SceneSpec
from posekit import Camera, Detector, ImageError, InvalidInputError, angle_between
from posekit.backends.apriltag import APRILTAG_PIXEL_OFFSET, AprilTagBackend
from posekit.pose import tag_object_points
from tests.conftest import CAMERA, scene, tag_spec


def deg(r1: np.ndarray, r2: np.ndarray) -> float:
    return float(np.degrees(angle_between(r1, r2)))


@pytest.fixture(scope="module")
def one_tag() -> tuple[Camera, np.ndarray, TagTruth, SceneSpec]:
    spec, image, truth = scene(tag_spec())
    return spec.camera_model(), image, truth[0], spec


@pytest.mark.parametrize("backend", ["apriltag", "aruco"])
def test_corners_frame_and_pose_match_ground_truth(backend: str, one_tag: tuple) -> None:
    camera, image, truth, _ = one_tag
    (det,) = posekit.detect(image, backend=backend, camera=camera, tag_size=0.16)
    assert det.family == "tag36h11" and det.id == truth.id and det.refined
    assert np.abs(det.corners - truth.corners).max() < 0.05
    assert np.linalg.norm(det.center - camera.project(truth.t)) < 0.05
    pose = det.pose
    assert pose is not None
    assert deg(pose.tag2cam.R, truth.R) < 0.1
    assert np.linalg.norm(pose.tag2cam.t - truth.t) / np.linalg.norm(truth.t) < 1e-3
    assert pose.pnp_agreement_deg < 1e-9
    np.testing.assert_allclose(pose.nose, truth.nose, atol=2e-4)
    np.testing.assert_allclose(pose.side, truth.side, atol=2e-4)


def test_apriltag_library_corners_sit_half_a_pixel_off_opencv_convention(one_tag: tuple) -> None:
    """The AprilTag library's corners are +0.5 px in x and y against the truth (its pixel
    convention, docs/conventions.md)."""
    _, image, truth, _ = one_tag
    (det,) = AprilTagBackend().detect(image)
    library = det.corners + APRILTAG_PIXEL_OFFSET  # as the library reported them
    offset = (library - truth.corners).mean(axis=0)
    np.testing.assert_allclose(offset, [0.5, 0.5], atol=0.05)
    assert np.abs(det.corners - truth.corners).max() < 0.1


@pytest.mark.parametrize("how", ["argument", "parameters"])
def test_opencvs_apriltag_corner_refinement_is_moved_to_opencvs_convention(
    how: str, one_tag: tuple
) -> None:
    """With ``CORNER_REFINE_APRILTAG`` OpenCV's candidates come from its port of the AprilTag
    quad detector, in AprilTag's pixel convention: OpenCV reports them about 0.46 px off in x
    and y, and the aruco backend moves them back as the apriltag backend does, however the
    method was chosen. They were left 0.46 px off."""
    from posekit.backends.aruco import ArucoBackend

    _, image, truth, _ = one_tag
    options: dict = (
        {"corner_refinement": "apriltag"}
        if how == "argument"
        else {"parameters": {"cornerRefinementMethod": cv2.aruco.CORNER_REFINE_APRILTAG}}
    )
    (det,) = ArucoBackend(**options).detect(image)
    offset = (det.corners - truth.corners).mean(axis=0)
    np.testing.assert_allclose(offset, [0.0, 0.0], atol=0.08)
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_APRILTAG
    raw, _ids, _ = cv2.aruco.ArucoDetector(dictionary, params).detectMarkers(image)
    reported = np.roll(raw[0].reshape(4, 2), -2, axis=0)  # OpenCV's corners, upright order
    assert 0.35 < (reported - truth.corners).mean() < 0.55


def test_opencv_image_of_an_apriltag_is_the_upright_tag_turned_180_degrees(one_tag: tuple) -> None:
    """OpenCV's corner 0 is the AprilTag-upright bottom-right corner, and a
    frame built on OpenCV's own order is the true frame turned 180 degrees about the normal."""
    camera, image, truth, _ = one_tag
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    corners, ids, _ = cv2.aruco.ArucoDetector(dictionary).detectMarkers(image)
    assert ids.ravel().tolist() == [truth.id]
    opencv = corners[0].reshape(4, 2)
    for i in range(4):  # OpenCV corner i falls on upright corner i + 2: TL on BR, TR on BL, ...
        distances = np.linalg.norm(truth.corners - opencv[i], axis=1)
        assert distances.argmin() == (i + 2) % 4 and distances.min() < 1.5
    ok, rvec, _tvec = cv2.solvePnP(
        tag_object_points(0.16), opencv, camera.K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE
    )
    assert ok
    R_opencv = cv2.Rodrigues(rvec)[0]
    about_normal = np.diag([-1.0, -1.0, 1.0])  # 180 degrees about the tag's z
    assert deg(R_opencv, truth.R @ about_normal) < 2.0  # integer corners: about a degree
    assert deg(R_opencv, truth.R) > 179.0


def test_both_backends_agree_on_one_tag(one_tag: tuple) -> None:
    camera, image, _, _ = one_tag
    (a,) = posekit.detect(image, backend="apriltag", camera=camera, tag_size=0.16)
    (b,) = posekit.detect(image, backend="aruco", camera=camera, tag_size=0.16)
    assert np.abs(a.corners - b.corners).max() < 0.03
    assert a.pose is not None and b.pose is not None
    assert deg(a.pose.tag2cam.R, b.pose.tag2cam.R) < 0.05
    assert a.pose.orientation.angle_to(b.pose.orientation, degrees=True) < 0.05


def test_both_ippe_solutions_are_reported_best_first() -> None:
    camera_spec, image, truth = scene(tag_spec(tilt_deg=(35.0, 10.0)))
    camera = camera_spec.camera_model()
    (det,) = posekit.detect(image, camera=camera, tag_size=0.16)
    pose = det.pose
    assert pose is not None and len(pose.solutions) == 2
    best, other = pose.solutions
    assert best.reprojection_error <= other.reprojection_error
    assert pose.ambiguity == pytest.approx(best.reprojection_error / other.reprojection_error)
    assert deg(best.tag2cam.R, truth[0].R) < 0.2
    assert deg(other.tag2cam.R, truth[0].R) > 5.0  # the flip about the line of sight
    # Each reported error is the RMS reprojection error of its own solution.
    obj = tag_object_points(0.16)
    for sol in pose.solutions:
        projected = camera.project(sol.tag2cam.apply(obj))
        rms = np.sqrt(((projected - det.corners) ** 2).sum(1).mean())
        assert sol.reprojection_error == pytest.approx(rms, rel=1e-9)
    assert pose.reprojection_error <= best.reprojection_error + 1e-12


def test_near_frontal_tag_is_flagged_ambiguous() -> None:
    spec, image, _ = scene(tag_spec(distance=3.0, tilt_deg=(1.0, 1.0)))
    (det,) = posekit.detect(image, camera=spec.camera_model(), tag_size=0.16)
    assert det.pose is not None
    assert det.pose.ambiguity > 0.3


def test_camera_orientation_is_the_optical_axis_in_the_tag_frame(one_tag: tuple) -> None:
    camera, image, _truth, _ = one_tag
    (det,) = posekit.detect(image, camera=camera, tag_size=0.16)
    assert det.pose is not None
    cam2tag = det.pose.cam2tag
    R = det.pose.camera_orientation.as_matrix()
    np.testing.assert_allclose(R[:, 0], cam2tag.R[:, 2], atol=1e-12)  # nose: optical axis
    np.testing.assert_allclose(R[:, 1], -cam2tag.R[:, 0], atol=1e-12)  # side: camera left
    # The camera looks at the tag: its nose points from the camera towards the tag centre.
    towards_tag = -cam2tag.t / np.linalg.norm(cam2tag.t)
    assert R[:, 0] @ towards_tag > 0.9


def test_lens_distortion_is_undistorted_with_the_cameras_model() -> None:
    spec, image, truth = scene(tag_spec(offset=(0.35, 0.2)), dist=(-0.3, 0.09, 0.0, 0.0, 0.0))
    camera = spec.camera_model()
    (det,) = posekit.detect(image, camera=camera, tag_size=0.16)
    assert det.pose is not None
    assert np.abs(det.corners - truth[0].corners).max() < 0.06
    assert deg(det.pose.tag2cam.R, truth[0].R) < 0.15
    pinhole = Camera(camera.K, width=1280, height=720)
    wrong = posekit.estimate_pose(det, pinhole, 0.16)
    assert deg(wrong.tag2cam.R, truth[0].R) > 1.0  # ignoring the coefficients costs degrees


def test_several_families_in_one_call_and_sizes_per_id() -> None:
    spec, image, truth = scene(
        tag_spec("tag36h11", 3, offset=(-0.25, 0.0)),
        tag_spec("tag25h9", 5, size=0.08, offset=(0.25, 0.0)),
    )
    camera = spec.camera_model()
    dets = posekit.detect(
        image,
        families=("tag36h11", "tag25h9"),
        camera=camera,
        tag_size=0.16,
        tag_sizes={("tag25h9", 5): 0.08},
    )
    assert [(d.family, d.id) for d in dets] == [("tag25h9", 5), ("tag36h11", 3)]
    by_family = {t.family: t for t in truth}
    for det in dets:
        assert det.pose is not None
        t_true = by_family[det.family].t
        assert np.linalg.norm(det.pose.tag2cam.t - t_true) / np.linalg.norm(t_true) < 2e-3
        assert det.pose.tag_size == by_family[det.family].size


def test_image_inputs_give_the_same_detections(one_tag: tuple, tmp_path: Path) -> None:
    _, image, _, _ = one_tag
    path = tmp_path / "tag.png"
    cv2.imwrite(str(path), image)
    bgr = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    variants = {
        "path": path,
        "str": str(path),
        "gray": image,
        "bgr": bgr,
        "bgra": cv2.cvtColor(bgr, cv2.COLOR_BGR2BGRA),
        "uint16": image.astype(np.uint16) * 257,
    }
    detector = Detector()
    reference = detector.detect(image)[0].corners
    for name, value in variants.items():
        (det,) = detector.detect(value)
        np.testing.assert_allclose(det.corners, reference, atol=1e-9, err_msg=name)


def test_bad_images_raise_image_error(tmp_path: Path) -> None:
    corrupt = tmp_path / "corrupt.png"
    corrupt.write_bytes(b"\x89PNG\r\n\x1a\n not really")
    empty = tmp_path / "empty.jpg"
    empty.write_bytes(b"")
    cases: list[tuple[object, str]] = [
        (tmp_path / "missing.png", "missing.png: no such image file"),
        (corrupt, "corrupt.png: not a readable image"),
        (empty, "empty.jpg: empty file"),
        (tmp_path, "not a file"),
        (np.zeros((0, 0), np.uint8), "non-empty image"),
        (np.zeros((10, 10), np.float32), "dtype uint8 or uint16"),
        (np.zeros((10, 10, 2), np.uint8), r"shape \(H, W\)"),
        ([[1, 2]], "a path or a numpy array"),
    ]
    for value, message in cases:
        with pytest.raises(ImageError, match=message):
            posekit.detect(value)


def test_bad_arguments_raise_posekit_errors(one_tag: tuple) -> None:
    camera, image, _, _ = one_tag
    with pytest.raises(InvalidInputError, match="tag_size to be a finite number > 0"):
        posekit.detect(image, camera=camera, tag_size=0.0)
    with pytest.raises(InvalidInputError, match="tag_size to be a finite number > 0"):
        posekit.estimate_pose(posekit.detect(image)[0], camera, -1.0)
    with pytest.raises(InvalidInputError, match="K to be invertible"):
        Camera(np.array([[0.0, 0, 1], [0, 0, 1], [0, 0, 1]]))
    with pytest.raises(InvalidInputError, match="family to be one of"):
        posekit.detect(image, families=("tag99h1",))
    with pytest.raises(InvalidInputError, match="backend to be one of"):
        posekit.detect(image, backend="magic")
    with pytest.raises(InvalidInputError, match="apriltag backend decodes"):
        posekit.detect(image, families=("DICT_4X4_50",))
    with pytest.raises(InvalidInputError, match=r"use camera\.scaled"):
        posekit.detect(cv2.resize(image, (640, 360)), camera=camera, tag_size=0.16)


def test_scaled_camera_accepts_a_resized_image(one_tag: tuple) -> None:
    camera, image, truth, _ = one_tag
    small = cv2.resize(image, (640, 360), interpolation=cv2.INTER_AREA)
    (det,) = posekit.detect(small, camera=camera.scaled(640, 360), tag_size=0.16)
    assert det.pose is not None
    assert deg(det.pose.tag2cam.R, truth.R) < 0.5
    assert abs(det.pose.distance / np.linalg.norm(truth.t) - 1.0) < 5e-3


def test_one_detector_from_several_threads() -> None:
    images = [scene(tag_spec(tag_id=i, offset=(0.05 * i, 0.0)), seed=i)[1] for i in range(4)]
    detector = Detector(families=("tag36h11",))
    serial = [[d.corners for d in detector.detect(im)] for im in images]
    results: dict[int, list[list[np.ndarray]]] = {}
    errors: list[BaseException] = []

    def work(k: int) -> None:
        try:
            results[k] = [[d.corners for d in detector.detect(im)] for im in images * 3]
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    for k in range(4):
        for got, want in zip(results[k], serial * 3, strict=True):
            assert len(got) == len(want) == 1
            np.testing.assert_array_equal(got[0], want[0])


def test_library_detectors_are_built_once_a_process_and_lent_one_thread_at_a_time(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """posekit.detect makes a backend a call, and building tag36h11's detector takes about
    50 ms: a second backend of the same settings builds none, and threads that detect at
    once each borrow their own."""
    import apriltag

    from posekit.backends.apriltag import AprilTagBackend

    built: list[object] = []
    library = apriltag.apriltag

    def counting(*args: object, **kwargs: object) -> object:
        built.append(library(*args, **kwargs))
        return built[-1]

    monkeypatch.setattr(apriltag, "apriltag", counting)
    blur = 0.0123  # settings no other test uses, so their detectors are this test's
    first = AprilTagBackend(blur=blur)
    assert len(built) == 1
    second = AprilTagBackend(blur=blur)
    assert len(built) == 1
    assert len(AprilTagBackend(blur=blur, decimate=1.0)._pools) == 1 and len(built) == 2

    (pool,) = first._pools.values()
    assert second._pools["tag36h11"] is pool
    with pool.borrow() as a, pool.borrow() as b:
        assert a is not b  # the second caller got a new one
    assert len(built) == 3
    with pool.borrow() as c:
        assert c in (a, b)  # and both are lent again
    assert len(built) == 3


@pytest.mark.skipif(not hasattr(os, "fork"), reason="os.fork is POSIX's")
@pytest.mark.filterwarnings("ignore:This process .* is multi-threaded:DeprecationWarning")
def test_a_child_forked_while_a_pool_was_locked_can_detect(one_tag: tuple) -> None:
    """A thread of the parent holding a pool's lock at the fork would leave the child's copy
    locked for ever (a child has only the forking thread)."""
    from posekit.backends.apriltag import AprilTagBackend

    _camera, image, truth, _spec = one_tag
    backend = AprilTagBackend()
    (pool,) = backend._pools.values()
    with pool._lock:  # as another thread would be, inside borrow
        pid = os.fork()
        if pid == 0:  # the child: detect, and report by exit code
            code = 0 if [d.id for d in backend.detect(image)] == [truth.id] else 3
            os._exit(code)
    deadline = time.monotonic() + 60
    while (done := os.waitpid(pid, os.WNOHANG)) == (0, 0) and time.monotonic() < deadline:
        time.sleep(0.01)
    if done == (0, 0):
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
    assert done != (0, 0), "the child hung on the pool's lock"
    assert os.waitstatus_to_exitcode(done[1]) == 0


def test_pnp_agreement_on_many_rendered_tags_both_backends() -> None:
    from data_synth.presets import make_scenes
    from data_synth.render import render_scene

    checked = {"apriltag": 0, "aruco": 0}
    tags = 0
    for spec in make_scenes("standard", 6, seed=42):
        image, truth = render_scene(spec)
        tags += len(truth)
        camera = spec.camera_model()
        for backend in checked:
            for det in posekit.detect(image, backend=backend, camera=camera, tag_size=0.16):
                assert det.pose is not None
                assert det.pose.pnp_agreement_deg < 1e-9
                checked[backend] += 1
    assert tags >= 12 and checked == {"apriltag": tags, "aruco": tags}  # every tag, both


def test_detection_keeps_its_own_contiguous_corners(one_tag: tuple) -> None:
    """A Detection made from a strided view (a column pick of a (T, 4, 2) array) must still
    work with OpenCV, which refuses such views; the pose matches the contiguous one."""
    camera, image, _, _ = one_tag
    (det,) = posekit.detect(image, camera=camera)
    stacked = np.stack([det.corners, det.corners])[:, [0, 1, 2, 3]]
    view = stacked[0]
    assert not view.flags["C_CONTIGUOUS"]
    strided = posekit.Detection(
        det.family, det.id, view, det.center, det.hamming, det.decision_margin, det.backend
    )
    assert strided.corners.flags["C_CONTIGUOUS"] and not strided.corners.flags["WRITEABLE"]
    ours = posekit.estimate_pose(strided, camera, 0.16)
    reference = posekit.estimate_pose(det, camera, 0.16)
    np.testing.assert_array_equal(ours.tag2cam.R, reference.tag2cam.R)


def test_edge_fit_at_the_rim_of_a_fisheye_image() -> None:
    """Band and blur limits are set in image pixels: at the rim of a fisheye image one image
    pixel spans several ideal ones, and a band chosen in ideal pixels saw only the blurred
    step. This tag's library corners are off by more than 1 px; the fit brings them within
    0.2 px (it was refused before the change, and kept the library's)."""
    from data_synth.dataset import dataset_specs
    from data_synth.render import render_scene

    spec = dataset_specs("fisheye", 10, 11)[9]
    image, truth = render_scene(spec)
    (expected,) = [t for t in truth if t.id == 231]
    camera = spec.camera_model()
    raw = Detector(camera=camera, refine=False).detect(image)
    fitted = Detector(camera=camera).detect(image)
    (before,) = [d for d in raw if d.id == 231]
    (after,) = [d for d in fitted if d.id == 231]
    assert np.linalg.norm(before.corners - expected.corners, axis=1).max() > 1.0
    assert after.refined
    assert np.linalg.norm(after.corners - expected.corners, axis=1).max() < 0.2


@pytest.mark.parametrize(("preset", "count"), [("standard", 5), ("distorted", 5), ("photo", 8)])
def test_detect_many_gives_what_detect_gives_image_by_image(preset: str, count: int) -> None:
    """Each side's fit stops on its own convergence, so batching images (as ``posekit detect``
    does, four per task) changes no corner: the same numbers, not merely close ones. Each
    image's sharpening is found on its own tags (`photo`: some images are found sharpened,
    some not, so a batch refits some of its tags only)."""
    from data_synth.dataset import dataset_specs
    from data_synth.render import render_scene

    specs = dataset_specs(preset, count, 3)
    images = [render_scene(spec)[0] for spec in specs]
    detector = Detector(camera=specs[0].camera_model(), tag_size=0.16)
    batched = detector.detect_many(images)
    one_by_one = [detector.detect(image) for image in images]
    assert [len(b) for b in batched] == [len(o) for o in one_by_one]
    assert sum(d.refined for ds in batched for d in ds) >= 8
    for got, want in zip(batched, one_by_one, strict=True):
        for a, b in zip(got, want, strict=True):
            assert (a.id, a.refined) == (b.id, b.refined)
            np.testing.assert_array_equal(a.corners, b.corners)
            assert a.pose is not None and b.pose is not None
            np.testing.assert_array_equal(a.pose.tag2cam.R, b.pose.tag2cam.R)


def test_refine_quads_many_takes_images_of_different_sizes(one_tag: tuple) -> None:
    """Without a camera, images in one batch may differ in size; each band reads its own."""
    from posekit.refine import refine_quads, refine_quads_many

    _camera, image, _, _ = one_tag
    (det,) = posekit.detect(image, refine=False)
    padded = np.pad(image, ((0, 37), (0, 53)), constant_values=int(image[0, 0]))
    quads = [det.corners[None], det.corners[None] + [11.0, 7.0]]
    shifted = np.zeros_like(padded)
    shifted[7:, 11:] = padded[:-7, :-11]
    both = refine_quads_many([image, shifted], quads, [[8], [8]])
    alone = [refine_quads(image, quads[0], [8])[0], refine_quads(shifted, quads[1], [8])[0]]
    for got, want in zip((both[0][0], both[1][0]), alone, strict=True):
        assert got.ok and want.ok
        np.testing.assert_array_equal(got.corners, want.corners)
    np.testing.assert_allclose(both[1][0].corners - [11.0, 7.0], both[0][0].corners, atol=1e-9)


def test_a_tag_size_in_a_list_is_an_input_error_not_a_type_error() -> None:
    """detect(tag_size=[0.16]) used to raise TypeError: unhashable type (the cache key)."""
    with pytest.raises(posekit.InvalidInputError, match="tag_size"):
        posekit.detect(np.zeros((48, 64), np.uint8), tag_size=[0.16])  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "options",
    [
        {"threads": 0},
        {"threads": -1},
        {"decimate": float("inf")},
        {"decimate": 0.5},
        {"max_hamming": 4},
    ],
)
def test_apriltag_options_that_crash_the_c_library_are_refused(options: dict) -> None:
    """threads=0 raised SIGFPE in the C library and threads=-1 SIGSEGV; decimate=inf crashed."""
    with pytest.raises(posekit.InvalidInputError, match=next(iter(options))):
        posekit.Detector(**options)


def test_fractional_decimation_other_than_1_5_is_refused(one_tag: tuple) -> None:
    """The library decimates by whole factors (and by 1.5) but scales its quads back by the
    factor given: at 1.25 it finds nothing where 1, 1.5 and 2 find the tag."""
    import apriltag

    _camera, image, truth, _spec = one_tag
    found = {
        factor: len(apriltag.apriltag("tag36h11", decimate=factor).detect(image))
        for factor in (1.0, 1.25, 1.5, 1.75, 2.0, 2.5)
    }
    assert found == {1.0: 1, 1.25: 0, 1.5: 1, 1.75: 0, 2.0: 1, 2.5: 0}
    for factor in (1.25, 1.75, 2.5):
        with pytest.raises(InvalidInputError, match=r"decimate to be a whole number >= 1 or 1\.5"):
            posekit.Detector(decimate=factor)
    for factor in (1.0, 1.5, 2.0, 3.0):
        assert [d.id for d in posekit.Detector(decimate=factor).detect(image)] == [truth.id]


def test_images_too_small_for_their_decimation_are_searched_not_crashed() -> None:
    """The C library segfaults below 3 rows after decimation and on 1-2 columns at a
    fractional factor; run in a child process so that a crash fails this test only."""
    code = (
        "import numpy as np, posekit\n"
        "for shape in [(1, 1), (2, 64), (4, 64), (8, 64), (64, 1), (64, 2), (720, 1280)]:\n"
        "    for decimate in (1.0, 1.5, 2.0, 4.0, 400.0):\n"
        "        d = posekit.Detector(decimate=decimate)\n"
        "        assert d.detect(np.zeros(shape, np.uint8)) == []\n"
        "print('ok')\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and done.stdout.strip() == "ok", (done.returncode, done.stderr)


def test_a_tag_in_an_image_too_small_to_decimate_is_still_found(one_tag: tuple) -> None:
    _camera, image, truth, _spec = one_tag
    corners = truth.corners
    x0, y0 = np.floor(corners.min(axis=0)).astype(int) - 6
    x1, y1 = np.ceil(corners.max(axis=0)).astype(int) + 6
    crop = np.ascontiguousarray(image[y0:y1, x0:x1])
    decimate = min(crop.shape[:2]) // 7 + 1  # under 8 pixels a side after decimation
    found = posekit.Detector(decimate=float(decimate)).detect(crop)
    assert [d.id for d in found] == [truth.id]
    np.testing.assert_allclose(found[0].corners, corners - [x0, y0], atol=0.5)


def test_a_wrong_camera_type_is_refused_even_after_a_camera_less_call() -> None:
    """detect()'s cache used to key a non-Camera camera as None: after a call without a
    camera, detect(camera="x") reused that detector and silently posed nothing."""
    image = np.zeros((48, 64), np.uint8)
    assert posekit.detect(image, tag_size=0.16) == []
    with pytest.raises(InvalidInputError, match=r"posekit\.Camera, got str"):
        posekit.detect(image, camera="camera.yaml", tag_size=0.16)  # type: ignore[arg-type]


def test_straightening_undoes_a_line_fit_on_curved_sides() -> None:
    """The model behind ``straighten_corners``: sides straight in ideal pixels, curved by a
    fisheye lens, fitted with straight lines in the image, meet away from the true corners;
    straightening those line-fit corners finds the true ones again."""
    from posekit.refine import _line_fit_corners, straighten_corners

    K = np.array([[620.0, 0.0, 639.5], [0.0, 620.0, 359.5], [0.0, 0.0, 1.0]])
    camera = Camera(K, np.array([-0.02, 0.004, 0.0, 0.0]), 1280, 720, model="fisheye")
    true = np.array(
        [
            [[100.0, 100.0], [140.0, 102.0], [138.0, 140.0], [99.0, 139.0]],
            [[1100.0, 600.0], [1150.0, 605.0], [1145.0, 660.0], [1098.0, 652.0]],
        ]
    )
    fitted = _line_fit_corners(true, camera)
    assert np.abs(fitted - true).max() > 0.05  # the rim's curvature moves them
    np.testing.assert_allclose(straighten_corners(fitted, camera), true, atol=1e-3)
    pinhole = Camera(K, np.zeros(5), 1280, 720)
    assert np.array_equal(straighten_corners(fitted, pinhole), fitted)


def test_a_fisheye_tags_sides_follow_the_lenss_stretch_of_the_blur(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The image's blur, in the ideal pixels the fit runs in, is wider where the lens
    stretches more: across a large fisheye tag's band it widens outwards from the image
    centre. Fitted with one width per side, the large tags of 20 `fisheye` scenes at blur
    1.2 (9 tags with cells over 10 px) sat 0.019 px out of the tag on average; with the
    width following the stretch (``STRETCH_BLUR``), 0.003."""
    import dataclasses

    import posekit.refine
    from data_synth.dataset import dataset_specs
    from data_synth.evaluate import detector_for, match_detections
    from data_synth.render import render_scene

    scenes = []
    for spec in dataset_specs("fisheye", 20, 0):
        spec = dataclasses.replace(spec, blur_sigma=1.2)
        scenes.append((spec, *render_scene(spec)))

    def outward() -> tuple[float, int]:
        shifts = []
        for spec, image, truths in scenes:
            detector = detector_for(truths, spec.camera_model())
            for m in match_detections(detector.detect(image), truths)[0]:
                corners = m.truth.corners
                cell = np.linalg.norm(corners - np.roll(corners, 1, axis=0), axis=1).mean() / 8
                if m.detection is None or not m.detection.refined or cell <= 10.0:
                    continue
                radial = corners - corners.mean(axis=0)
                radial /= np.linalg.norm(radial, axis=1, keepdims=True)
                shifts.append(float(((m.detection.corners - corners) * radial).sum(1).mean()))
        return float(np.mean(shifts)), len(shifts)

    followed, n = outward()
    monkeypatch.setattr(posekit.refine, "STRETCH_BLUR", False)
    one_width, _ = outward()
    assert n >= 6
    assert abs(followed) < 0.5 * one_width and one_width > 0.01, (followed, one_width)


@pytest.fixture(scope="module")
def fisheye_room() -> tuple:
    """12 fisheye room views (fx 620): the camera, each view's truth, and its detections
    with and without the edge fit. The fit takes cells down to 2.8 px here, its limit until
    December 2026, so that the 20 smallest tags keep the library's corners (2.4 px would
    leave 8): the tests on them are about those corners."""
    import posekit.refine
    from data_synth.render import render_scene
    from data_synth.room import room_specs

    lens = CameraSpec(620.0, 620.0, 639.5, 359.5, dist=(-0.02, 0.004, 0.0, 0.0), model="fisheye")
    room, specs = room_specs(12, seed=1, camera=lens)
    model = specs[0].camera_model()
    sizes = {tag.key: tag.size for tag in room.layout}
    detector = Detector(("tag36h11", "tag25h9"), camera=model, tag_sizes=sizes)
    library = Detector(("tag36h11", "tag25h9"), camera=model, tag_sizes=sizes, refine=False)
    views = []
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(posekit.refine, "MIN_CELL_PX_KNOWN", 2.8)
        for spec in specs:
            image, truths = render_scene(spec)
            views.append((truths, detector.detect(image), library.detect(image)))
    return model, views


def test_tags_the_fit_leaves_alone_lose_the_lens_curvature_bias(fisheye_room: tuple) -> None:
    """Tags with cells under ``MIN_CELL_PX`` keep the AprilTag library's corners, which sat
    0.041 px outward from the image centre on average (straight lines through curved sides);
    straightened, 0.0023 px."""
    from data_synth.evaluate import match_detections

    model, views = fisheye_room
    outward: dict[str, list[float]] = {"posekit": [], "library": []}
    for truths, found, raw in views:
        mine, _ = match_detections(found, truths)
        theirs, _ = match_detections(raw, truths)
        for m, lib in zip(mine, theirs, strict=True):
            if m.detection is None or m.detection.refined or lib.detection is None:
                continue
            radial = m.truth.corners - model.K[:2, 2]
            radial /= np.linalg.norm(radial, axis=1, keepdims=True)
            for name, det in (("posekit", m.detection), ("library", lib.detection)):
                outward[name] += list(((det.corners - m.truth.corners) * radial).sum(1))
    assert len(outward["posekit"]) >= 60  # 20 tags: the fit takes the rest (2.8 px cells and up)
    assert np.mean(outward["library"]) > 0.03
    assert abs(np.mean(outward["posekit"])) < 0.01


def test_unrefined_corner_covariance_follows_the_lens(fisheye_room: tuple) -> None:
    """Corners without an edge fit get an isotropic covariance in the image, carried into
    ideal pixels by the lens's Jacobian, sigma sqrt(2) times the pose's RMS reprojection
    distance (the pose takes 6 of the 8 degrees of freedom). Against the truth their
    chi-square per degree of freedom has median 1.7 (2.6 with sigma the RMS distance itself;
    2.9 when it was isotropic in ideal pixels, where the fisheye rim stretches errors 2-3x).
    The fit takes cells down to 2.8 px in these views (the fixture), so 20 tags are left
    unrefined, the smallest."""
    from data_synth.evaluate import match_detections
    from posekit.pose import corner_covariance_ideal

    model, views = fisheye_room
    chi2 = []
    for truths, found, _raw in views:
        for m in match_detections(found, truths)[0]:
            det = m.detection
            if det is None or det.pose is None or det.refined:
                continue
            error = model.undistort_points(det.corners) - model.undistort_points(m.truth.corners)
            error = error.reshape(8)
            chi2.append(float(error @ np.linalg.solve(corner_covariance_ideal(det, model), error)))
    assert len(chi2) >= 15
    assert 0.6 < np.median(chi2) / 8.0 < 2.2


@pytest.fixture(scope="module")
def far_views() -> dict[str, list[tuple[list[TagTruth], list, list]]]:
    """The `far` preset's 40 scenes (seed 0) on its textured background and on white paper
    (``"flat"``):
    the truth, posekit's defaults and the AprilTag library at decimation 1."""
    import dataclasses

    from data_synth.dataset import dataset_specs
    from data_synth.evaluate import detector_for
    from data_synth.render import render_scene

    library = Detector(refine=False, decimate=1.0)
    views: dict[str, list[tuple[list[TagTruth], list, list]]] = {}
    for background in ("texture", "flat"):
        views[background] = []
        for spec in dataset_specs("far", 40, 0):
            if background == "flat":  # white paper around the tags
                spec = dataclasses.replace(spec, background="flat", background_gray=spec.white)
            image, truths = render_scene(spec)
            found = detector_for(truths, spec.camera_model()).detect(image)
            views[background].append((truths, found, library.detect(image)))
    return views


def _cells_px(truth: TagTruth) -> float:
    sides = np.linalg.norm(truth.corners - np.roll(truth.corners, 1, axis=0), axis=1)
    return float(sides.min()) / posekit.get_family(truth.family).width_at_border


def test_small_tags_are_fitted_with_their_cells_and_beat_the_library(far_views: dict) -> None:
    """Tags with 2.8-3.5 px cells were left to the backend (the band cannot avoid the data
    cells); with the decoded cells in the model they are fitted, and their corners beat the
    AprilTag library's at decimation 1 (0.030 against 0.070 px, median, on these scenes)."""
    from data_synth.evaluate import match_detections

    ours, theirs, refined = [], [], []
    for truths, found, library in far_views["texture"]:
        mine, _ = match_detections(found, truths)
        lib, _ = match_detections(library, truths)
        for m, other in zip(mine, lib, strict=True):
            if m.detection is None or other.detection is None or m.truth.visible_fraction < 1:
                continue
            if 2.8 <= _cells_px(m.truth) < 3.5:
                refined.append(m.detection.refined)
                ours.append(m.corner_error)
                theirs.append(other.corner_error)
    assert len(ours) >= 10
    assert np.mean(refined) > 0.9
    assert np.median(ours) < 0.6 * np.median(theirs)


def test_white_data_cells_no_longer_pull_small_tags_sides_inward(far_views: dict) -> None:
    """The band of a tag with cells under 3.5 px cannot clear the data cells or the quiet
    zone's edge; modelled, they no longer bias it. On white paper the plain step put the
    corners of 3.5-4.5 px tags 0.020 px outward on average (white data cells leaking into
    the border's side of the band); with the cells modelled, 2.8-3.5 px tags' corners sit
    0.003 px from the truth on average."""
    from data_synth.evaluate import match_detections

    outward = []
    for truths, found, _library in far_views["flat"]:
        for m in match_detections(found, truths)[0]:
            if m.detection is None or not m.detection.refined or m.truth.visible_fraction < 1:
                continue
            if 2.8 <= _cells_px(m.truth) < 3.5:
                t = m.truth.corners
                out = (t - t.mean(0)) / np.linalg.norm(t - t.mean(0), axis=1, keepdims=True)
                outward.append(float(((m.detection.corners - t) * out).sum(1).mean()))
    assert len(outward) >= 10
    assert abs(np.mean(outward)) < 0.007


def _saturated_views(
    jpeg_quality: int | None,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], list[npt.NDArray[np.uint8]]]:
    """Outward corner errors (px, 6 views x 4 corners) of posekit's and the library's corners
    of a tag on paper brighter than the sensor (white 235 x 1.15 = 270 before the clip at
    255), the images JPEG-compressed at ``jpeg_quality`` (None: raw), and the images."""
    from dataclasses import replace

    from data_synth.render import render_scene

    ours, theirs, images = [], [], []
    for k in range(6):
        tag = tag_spec(tag_id=3, distance=1.6, tilt_deg=(35.0, -20.0), spin_deg=10.0 + 7 * k)
        spec = SceneSpec(
            1280,
            720,
            CAMERA,
            (tag,),
            seed=k,
            blur_sigma=0.8,
            noise_sigma=2.0,
            jpeg_quality=jpeg_quality,
        )
        image, (truth,) = render_scene(replace(spec, gain=1.15))
        (found,) = posekit.detect(image, camera=spec.camera_model(), tag_size=0.16)
        (library,) = AprilTagBackend(decimate=1.0).detect(image)
        t = truth.corners
        out = (t - t.mean(0)) / np.linalg.norm(t - t.mean(0), axis=1, keepdims=True)
        ours.append(((found.corners - t) * out).sum(1))
        theirs.append(((library.corners - t) * out).sum(1))
        images.append(image)
    return np.array(ours), np.array(theirs), images


def test_a_white_clipped_by_the_sensor_no_longer_pulls_the_sides_inward() -> None:
    """Paper brighter than the sensor's 255: the white side of each step is cut flat, and a
    step fitted to it as it is (the library's line fit, and posekit's before) shrinks the
    tag by about 0.1 px (measured 0.096 px, the library 0.101). posekit's fit takes a pixel
    at 255 as a censored measurement (0.007 px; 0.009 when it only dropped those whose model
    was past 255)."""
    ours, theirs, images = _saturated_views(None)
    assert all((image == 255).sum() > 2000 for image in images)  # the white cells, quiet zone
    assert np.mean(theirs) < -0.07  # the clipped white moves the library's sides inward
    assert abs(np.mean(ours)) < 0.02 and np.abs(ours).max() < 0.05


def test_a_white_clipped_before_jpeg_no_longer_pulls_the_sides_inward() -> None:
    """The same paper brighter than the sensor, then JPEG at quality 90, as a camera writes
    it: the rounding takes about 40 % of the saturated pixels off 255, and fitted as
    measurements they put the sides 0.10 px inside the tag (0.125 px at worst), as far as
    the library's. Fitted as the decoder's clamp of what the sensor clipped (Tobit's
    censored likelihood at 255, ``posekit.refine._censored``), 0.031 px (0.048 at worst)."""
    ours, theirs, images = _saturated_views(90)
    for image in images:  # JPEG took the saturated pixels off the limit
        assert 0.2 < (image[image >= 250] < 255).mean() < 0.6
    assert np.mean(theirs) < -0.08
    assert abs(np.mean(ours)) < 0.045 and np.abs(ours).max() < 0.07


def _tilted_views(tilt_deg: tuple[float, float], distance: float) -> list[float]:
    """RMS corner errors (px) of a 0.06 m tag seen from ``distance`` at ``tilt_deg``, four
    spins and noise seeds (noise 1 grey level, so that what is left is the fit's bias)."""
    from data_synth.render import render_scene

    errors = []
    for k in range(4):
        tag = tag_spec(
            tag_id=5 + k, size=0.06, distance=distance, tilt_deg=tilt_deg, spin_deg=10 + 20 * k
        )
        spec = SceneSpec(1280, 720, CAMERA, (tag,), seed=k, blur_sigma=0.8, noise_sigma=1.0)
        image, (truth,) = render_scene(spec)
        (found,) = posekit.detect(image, camera=spec.camera_model(), tag_size=0.06)
        assert found.refined
        errors.append(float(np.sqrt(np.mean((found.corners - truth.corners) ** 2))))
    return errors


def test_a_declined_small_tag_keeps_the_librarys_full_resolution_corners() -> None:
    """A 0.06 m tag at 2.2 m (23 px sides, 2.9 px cells): the library's quad at decimation 2
    puts one corner 1.8 px from the truth, and the edge fit declines that start, so posekit
    returned it. It now takes that tag's corners from the library at decimation 1 in a
    crop around the quad (0.2 px), and still says the edge fit did not refine them."""
    from data_synth.render import render_scene

    tag = tag_spec(tag_id=3, size=0.06, distance=2.2, tilt_deg=(35.0, -20.0), spin_deg=38.0)
    spec = SceneSpec(1280, 720, CAMERA, (tag,), seed=4, blur_sigma=0.8, noise_sigma=2.0)
    image, (truth,) = render_scene(spec)
    (decimated,) = AprilTagBackend(decimate=2.0).detect(image)
    assert np.linalg.norm(decimated.corners - truth.corners, axis=1).max() > 1.0
    (found,) = posekit.detect(image, camera=spec.camera_model(), tag_size=0.06)
    assert not found.refined
    assert np.linalg.norm(found.corners - truth.corners, axis=1).max() < 0.4
    (library,) = AprilTagBackend(decimate=1.0).detect(image)  # the crop's are the image's
    np.testing.assert_allclose(found.corners, library.corners, atol=0.01)


def test_a_tilted_tags_band_stays_clear_of_its_foreshortened_border() -> None:
    """Tilted 50 and 40 degrees at 1.4 m, the tag's shortest side has 3.7 px cells, but
    across its long sides the border is 2.8 px deep at the far end: a band as wide as the
    shortest side's cells reached into the data cells (0.088-0.104 px RMS before, measured,
    with the plain step). The band now stays within the border's depth."""
    errors = _tilted_views((50.0, 40.0), 1.4)
    assert np.mean(errors) < 0.07, errors  # 0.057 measured


def test_a_tilted_small_tags_cells_are_placed_through_its_homography() -> None:
    """A 0.06 m tag at 1.4 m tilted 55 and 30 degrees has 3.4 px cells, modelled with the
    steps of the data cells next to its border. Their places along each side came from the
    pixel's place along the side in the image, up to a third of a cell off on a tag this
    tilted (0.055-0.088 px RMS, measured); through the tag's homography they are where the
    cells are (0.019-0.036 px)."""
    errors = _tilted_views((55.0, 30.0), 1.4)
    assert np.mean(errors) < 0.045, errors  # 0.025 measured


def test_tags_with_cells_up_to_6_px_are_fitted_with_their_neighbours_steps(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Cells of 3.6-5 px: the band reaches 0.8 of a cell into the border and out into the
    quiet zone, where the first data row's step back to white and the quiet zone's outer
    edge still blur into it. The plain step left their tails in the fit; with the cells
    modelled (``MODEL_CELL_PX``, 6 px) the corners are a third closer. Noise 0.5, and the
    blur before the pixels integrate, as a lens blurs, so that what is left is the fit's own
    error."""
    import posekit.refine
    from data_synth.render import render_scene

    def errors() -> float:
        out = []
        for k, cell_px in enumerate((3.7, 4.0, 4.4, 4.8) * 3):
            tag = tag_spec(
                tag_id=11 + k,
                size=0.06,
                distance=900.0 * 0.06 / 8 / cell_px,
                tilt_deg=(25.0 - 4 * k, 15.0 + 3 * k),
                spin_deg=7.0 + 29 * k,
            )
            spec = SceneSpec(
                1280, 720, CAMERA, (tag,), seed=k, blur_sigma=0.8, noise_sigma=0.5, blur_first=True
            )
            image, (truth,) = render_scene(spec)
            (found,) = posekit.detect(image, camera=spec.camera_model(), tag_size=0.06)
            assert found.refined
            out.append(float(np.linalg.norm(found.corners - truth.corners, axis=1).mean()))
        return float(np.mean(out))

    modelled = errors()
    monkeypatch.setattr(posekit.refine, "MODEL_CELL_PX", posekit.refine.MIN_CELL_PX)
    plain = errors()
    assert modelled < 0.75 * plain, (modelled, plain)  # 0.0111 against 0.0175 px measured


def test_a_steep_tags_acute_corners_no_longer_bend_its_sides(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Seen 65-75 degrees off its normal, a tag's corners in the image are acute, and the
    neighbouring side's blurred step reaches along a side further than the band's margin
    from the corner. The band now also keeps that margin from the neighbouring sides' lines;
    without it (the lines moved out of reach) the corners are further off. Noise 0.5 and
    the blur before the pixels integrate, so that what is left is the fit's own error.
    Since the sides share their tag's levels (``POOL_LEVELS``) the step bends them much
    less (0.0020 px RMS out of reach, 0.0086 with each side's own levels)."""
    import posekit.refine
    from data_synth.render import render_scene

    def rms() -> float:
        errors = []
        for k in range(8):
            tag = tag_spec(
                tag_id=20 + k, distance=0.9, tilt_deg=(65.0 + 10 * (k % 2), 8.0), spin_deg=23 * k
            )
            spec = SceneSpec(
                1280, 720, CAMERA, (tag,), seed=k, blur_sigma=0.8, noise_sigma=0.5, blur_first=True
            )
            image, (truth,) = render_scene(spec)
            (found,) = posekit.detect(image, camera=spec.camera_model(), tag_size=0.16)
            assert found.refined
            errors.append(float(np.sqrt(np.mean((found.corners - truth.corners) ** 2))))
        return float(np.mean(errors))

    kept_clear = rms()
    lines = posekit.refine._neighbour_lines
    monkeypatch.setattr(
        posekit.refine,
        "_neighbour_lines",
        lambda p, q: lines(p, q) + np.array([0.0, 0.0, 1e9]),  # every pixel far from them
    )
    assert kept_clear < 0.85 * rms(), kept_clear  # 0.0015 against 0.0020 px measured


@pytest.fixture(scope="module")
def small_renders() -> list[tuple[tuple[np.ndarray, list[TagTruth]], SceneSpec]]:
    """The `small` preset's 20 scenes (seed 0), rendered, with their specs."""
    from data_synth.presets import make_scenes
    from data_synth.render import render_scene

    return [(render_scene(spec), spec) for spec in make_scenes("small", 20, seed=0)]


def test_a_tags_sides_share_its_levels(
    monkeypatch: pytest.MonkeyPatch, small_renders: list
) -> None:
    """A side's own black level and step trade off against its line where its band is narrow;
    a tag's four sides share one of each (a plane over the image, for a light gradient), and
    on the `small` renders (JPEG 80, noise, an illumination ramp) its corners are a third
    closer to the truth than with each side's own (0.049 against 0.071 px measured)."""
    import posekit.refine
    from data_synth.evaluate import detector_for, match_detections

    def corner_median() -> float:
        errors: list[float] = []
        for (image, truths), spec in small_renders:
            camera = spec.camera.to_camera(spec.width, spec.height)
            for m in match_detections(detector_for(truths, camera).detect(image), truths)[0]:
                if m.detection is not None and m.truth.visible_fraction >= 1.0:
                    errors.extend(m.corner_errors)
        assert len(errors) >= 200
        return float(np.median(errors))

    pooled = corner_median()
    monkeypatch.setattr(posekit.refine, "POOL_LEVELS", False)
    assert pooled < 0.85 * corner_median(), pooled


def test_the_edge_fit_converges_on_sharpened_photos(monkeypatch: pytest.MonkeyPatch) -> None:
    """On the `photo` renders (sharp lens, sharpening halos, JPEG) the fit's iterations (6, and
    12 for a side with pixels at 255, ``_CENSORED_ITERATIONS``) leave a tag's corners where 60
    would: within 0.001 px for all but 1 of 46 refined tags. Before the edge width's step was
    bounded and C's damping floored, 26 of 44 were not (up to 0.2 px off): their first steps
    were rejected (``_S_SHRINK``, ``_C_DAMPING``). With the decoder's clamp modelled and 6
    iterations for all, 5 were not (up to 0.13 px)."""
    import posekit.refine
    from data_synth.dataset import dataset_specs
    from data_synth.evaluate import detector_for
    from data_synth.render import render_scene

    changes = []
    for spec in dataset_specs("photo", 20, 11):
        image, truths = render_scene(spec)
        detector = detector_for(truths, spec.camera_model())
        corners = {}
        for iterations in (None, 60):
            if iterations is not None:
                monkeypatch.setattr(posekit.refine, "_ITERATIONS", iterations)
                monkeypatch.setattr(posekit.refine, "_CENSORED_ITERATIONS", iterations)
            corners[iterations] = {d.id: d.corners for d in detector.detect(image) if d.refined}
        changes += [
            float(np.abs(corners[None][i] - corners[60][i]).max())
            for i in corners[None].keys() & corners[60].keys()
        ]
    assert len(changes) >= 40
    assert np.mean(np.array(changes) > 1e-3) < 0.1, sorted(changes)[-5:]


def test_the_corner_covariance_moves_the_sides_together_with_their_shared_levels(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The tag's shared levels' error moves all four sides together: in and out (the tag's
    size, so its range), which independent sides would call four times less likely than it
    is. Over 40 noise seeds of one tag per cell size (3, 4 and 6 px), the variance of the
    corners' mean outward shift against the covariance's prediction: 0.56, 0.67 and 1.13
    measured (40 seeds each: about 20 % sampling error), 1.48, 1.34 and 2.43 with the sides'
    covariance taken independent. The views are 640x360, the tag at their centre (1280x720,
    twice the time: 0.49, 0.67, 0.96 and 1.30, 1.33, 2.07)."""
    import posekit.refine
    from data_synth.render import render_scene
    from posekit.pose import corner_covariance_ideal

    views: dict[float, list] = {}  # cell size -> (spec, image, truths) per noise seed
    camera = CameraSpec(900.0, 900.0, 319.5, 179.5)
    for cell_px in (3.0, 4.0, 6.0):
        tag = tag_spec(
            tag_id=3, size=0.06, distance=900.0 * 0.06 / 8 / cell_px, tilt_deg=(20.0, 10.0)
        )
        specs = [
            SceneSpec(640, 360, camera, (tag,), seed=seed, blur_sigma=0.8, noise_sigma=4.0)
            for seed in range(40)
        ]
        views[cell_px] = [(spec, *render_scene(spec)) for spec in specs]

    def variance_ratios() -> list[float]:
        ratios = []
        for seeds in views.values():
            shifts, predicted = [], []
            for spec, image, (truth,) in seeds:
                (found,) = posekit.detect(image, camera=spec.camera_model(), tag_size=0.06)
                assert found.refined
                t = truth.corners
                outward = ((t - t.mean(0)) / np.linalg.norm(t - t.mean(0), axis=1)[:, None]) / 4
                w = outward.reshape(8)
                shifts.append(float(w @ (found.corners - t).reshape(8)))
                predicted.append(float(w @ corner_covariance_ideal(found, spec.camera_model()) @ w))
            ratios.append(float(np.var(shifts) / np.mean(predicted)))
        return ratios

    together = variance_ratios()
    assert all(0.35 < r < 1.5 for r in together), together
    covariance = posekit.refine._corner_covariance
    monkeypatch.setattr(
        posekit.refine,
        "_corner_covariance",
        lambda normals, corners, line_cov, line_shared=None, line_jpeg=None: covariance(
            normals, corners, line_cov
        ),
    )
    apart = variance_ratios()
    assert np.mean(apart) > 1.2 * np.mean(together), (together, apart)


def test_the_corner_covariance_holds_the_sub_pixel_phase_of_sides_along_the_pixel_axes(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A side along a pixel row or column keeps one sub-pixel phase from end to end, and a
    filter of the integrated pixels (data_synth's blur, a camera's demosaicing) moves it by
    that phase's error, which no pixel's residual shows (``posekit.refine.PHASE_ERROR_PX``).
    A fronto, unturned 0.10 m tag at 2 m (cells 4.5 px) at 16 sub-pixel places, blur 0.8,
    noise 3: the corners' chi-square per degree of freedom against the truth was 1.09
    measured, 4.27 without the phase's variance. Turned by 10 degrees its sides sweep the
    phases, and the covariance hardly changes (0.69 with it and 0.70 without)."""
    import posekit.refine
    from data_synth.evaluate import corner_chi2, match_detections

    views = []
    for k in range(16):
        shift = k / 16 * 2.0 / 900.0  # a sixteenth of a pixel each step, along x and y
        for spin in (0.0, 10.0):
            tag = tag_spec(
                tag_id=3,
                size=0.10,
                distance=2.0,
                tilt_deg=(0.0, 0.0),
                spin_deg=spin,
                offset=(shift, 0.37 * shift),
            )
            views.append((spin, *scene(tag, seed=k)))

    def chi2(spin: float) -> float:
        values = []
        for turned, spec, image, truths in views:
            if turned == spin:
                camera = spec.camera_model()
                found = posekit.detect(image, camera=camera, tag_size=0.10)
                (match,) = match_detections(found, truths)[0]
                assert match.detection is not None and match.detection.refined
                values.append(corner_chi2(match, camera))
        return float(np.mean(values))

    with_phase = chi2(0.0), chi2(10.0)
    monkeypatch.setattr(posekit.refine, "PHASE_ERROR_PX", 0.0)
    without = chi2(0.0), chi2(10.0)
    assert 0.6 < with_phase[0] < 1.6 and without[0] > 2.0, (with_phase, without)
    assert with_phase[1] > 0.9 * without[1], (with_phase, without)


def test_a_singular_matrix_leaves_the_other_edges_inverses_as_they_are_alone() -> None:
    """numpy inverts a stack of matrices or raises for all; the edge fit's covariances and
    pooled levels invert per matrix then, so that a degenerate edge batched with others
    changes none of theirs (``Detector.detect_many`` gives what ``detect`` gives)."""
    from posekit.refine import _inverse

    rng = np.random.default_rng(0)
    a = rng.normal(size=(3, 8, 8))
    healthy = a @ a.transpose(0, 2, 1) + np.eye(8)
    stack = np.concatenate([healthy[:2], np.zeros((1, 8, 8)), healthy[2:]])
    out = _inverse(stack)
    np.testing.assert_array_equal(out[[0, 1, 3]], np.linalg.inv(healthy))
    np.testing.assert_array_equal(out[2], np.zeros((8, 8)))


@pytest.mark.parametrize("with_cells", [False, True])
def test_a_quad_with_its_corners_on_a_line_is_refused_not_an_error(with_cells: bool) -> None:
    """The edge fit places a tag's cells through its homography, which a quad with its
    corners on one line does not have: the fit refuses it (``ok`` False, the corners as
    given) instead of raising numpy's LinAlgError (it did, with the cells given)."""
    from posekit.families import printed_cells
    from posekit.refine import refine_quads_many

    gray = np.full((100, 100), 200, np.uint8)
    gray[30:60, 30:60] = 40
    cells = [[printed_cells(posekit.get_family("tag36h11"), 3)]] if with_cells else None
    on_a_line = [[30, 30], [40, 30], [50, 30], [60, 30]]
    folded = [[30, 30], [60, 30], [30, 30], [60, 30]]
    for quad in (on_a_line, folded):
        corners = np.array([quad], dtype=float)
        with np.errstate(divide="raise", invalid="raise"):
            (fit,) = refine_quads_many([gray], [corners], [[8]], cells=cells)[0]
        assert not fit.ok
        np.testing.assert_array_equal(fit.corners, corners[0])


def _refined_chi2_mean(
    scenes: list[tuple[tuple[np.ndarray, list[TagTruth]], SceneSpec]], whole_only: bool = False
) -> float:
    """The mean corner chi-square per degree of freedom (``data_synth.evaluate.corner_chi2``)
    of the refined tags posekit finds in rendered ``scenes`` (only those fully in view with
    ``whole_only``), over at least 40."""
    from data_synth.evaluate import corner_chi2, detector_for, match_detections

    values = []
    for (image, truths), spec in scenes:
        camera = spec.camera.to_camera(spec.width, spec.height)
        for m in match_detections(detector_for(truths, camera).detect(image), truths)[0]:
            whole = m.truth.visible_fraction >= 1 or not whole_only
            if m.detection is not None and m.detection.refined and whole:
                values.append(corner_chi2(m, camera))
    assert len(values) >= 40
    return float(np.nanmean(values))


def test_edge_fit_covariance_counts_jpegs_correlated_residuals(
    monkeypatch: pytest.MonkeyPatch, small_renders: list
) -> None:
    """On the ``small`` renders (JPEG 80) neighbouring residuals correlate, so the edge fit's
    independent-pixel covariance is too small: on these 20 scenes the corners' chi-square per
    degree of freedom against the truth is 1.34 without the scaling, and 0.95 scaled by the
    correlation on each side's flat part (1.81 and 1.19 before the JPEG rounding's own
    covariance, ``posekit.refine._jpeg_lines``; 2.14 and 1.41 before the sides shared their
    tag's levels)."""
    from posekit import refine

    scaled = _refined_chi2_mean(small_renders)
    monkeypatch.setattr(refine, "MAX_CORRELATION", 0.0)
    unscaled = _refined_chi2_mean(small_renders)
    assert 0.8 < scaled < 1.25 and unscaled > 1.3 * scaled, (scaled, unscaled)


def test_edge_fit_covariance_holds_jpegs_rounding(monkeypatch: pytest.MonkeyPatch) -> None:
    """JPEG's rounding error is smooth over each 8x8 block, so it moves a whole side where the
    edge crosses the blocks at one phase, and a large tag's residuals, which average it down
    along the side, do not show it. posekit reads the image's quantisation back from its
    pixels (``posekit.jpeg``) and adds the rounding's covariance of the lines
    (``posekit.refine._jpeg_lines``). On the `jpeg` renders (quality 50-75) the corners'
    chi-square per degree of freedom against the truth is 1.12 with it and 2.18 without
    (20 scenes, seed 0, 54 tags). It was 0.815 while a large tag's covariance added the
    rounding error of the noisy coefficients to its residuals', which hold the same noise,
    and two tags with sides along the pixel rows, whose sub-pixel phase the covariance did
    not hold (``posekit.refine.PHASE_ERROR_PX``), carried that mean (chi-square 6.6 and 3.2);
    without them it was 0.70, and its median-based figure 0.60."""
    from data_synth.presets import make_scenes
    from data_synth.render import render_scene
    from posekit.jpeg import Quantisation

    scenes = [(render_scene(spec), spec) for spec in make_scenes("jpeg", 20, seed=0)]
    held = _refined_chi2_mean(scenes, whole_only=True)
    monkeypatch.setattr(Quantisation, "from_image", lambda gray: None)
    without = _refined_chi2_mean(scenes, whole_only=True)
    assert 0.8 <= held <= 1.25 and without > 1.6 * held, (held, without)


def test_jpegs_rounding_is_taken_off_large_tags_sides(monkeypatch: pytest.MonkeyPatch) -> None:
    """Where a tag's cells are 8 px or more, the JPEG blocks at its sides hold its border and
    quiet zone only: the fitted quad, compressed block by block with the image's steps,
    predicts the rounding error that moved each side (``posekit.refine._jpeg_lines``), and
    the fit takes it off. On the `jpeg` renders' tags with sides over 120 px (quality
    50-75), the corners' mean error is 0.0144 px with it and 0.0295 px without (40 scenes,
    seed 0, 27 tags); on 60 scenes, 0.0139 against 0.0293, and 0.0091 uncompressed."""
    from data_synth.evaluate import detector_for, match_detections
    from data_synth.presets import make_scenes
    from data_synth.render import render_scene
    from posekit import refine

    scenes = [(render_scene(spec), spec) for spec in make_scenes("jpeg", 40, seed=0)]

    def large_tags_error() -> float:
        errors = []
        for (image, truths), spec in scenes:
            camera = spec.camera.to_camera(spec.width, spec.height)
            for m in match_detections(detector_for(truths, camera).detect(image), truths)[0]:
                det = m.detection
                if det is None or not det.refined or m.truth.visible_fraction < 1:
                    continue
                if np.linalg.norm(np.roll(det.corners, -1, 0) - det.corners, axis=1).mean() > 120:
                    errors.append(np.linalg.norm(det.corners - m.truth.corners, axis=1).mean())
        assert len(errors) >= 20
        return float(np.mean(errors))

    taken_off = large_tags_error()
    monkeypatch.setattr(refine, "JPEG_MODEL_CELL_PX", np.inf)
    left_in = large_tags_error()
    assert taken_off < 0.7 * left_in, (taken_off, left_in)


@pytest.mark.parametrize("step", [4.0, 16.0, 60.0])
def test_jpegs_rounding_moments_are_the_sampled_ones(step: float) -> None:
    """The mean and variance of a decoded coefficient's error against the noiseless one, ``Q
    round((c + n) / Q) - c``, over normal noise, from the sawtooth's damped Fourier series
    (``posekit.refine._rounding_moments``), against 50 000 samples: little noise gives the
    rounding itself and next to no spread (the rounding takes the noise off again), noise of
    half a step or more none on average and ``Q^2 / 12 + sigma^2`` spread. The rounding error
    of ``c + n`` alone, which the covariance took until it held the noise too, has a spread
    of about sigma^2 under little noise, which the decoded pixels do not have."""
    from posekit.refine import _rounding_moments

    rng = np.random.default_rng(5)
    c = np.linspace(-1.7 * step, 1.7 * step, 64).reshape(1, 8, 8)
    steps = np.full_like(c, step)
    for sigma in (step / 20, step / 6, step / 2):
        mean, variance = _rounding_moments(c, steps, np.array([sigma]))
        n = rng.normal(0.0, sigma, (50_000, 1, 1, 1))
        error = step * np.round((c + n) / step) - c
        np.testing.assert_allclose(mean, error.mean(axis=0), atol=0.02 * step)
        np.testing.assert_allclose(variance, error.var(axis=0), atol=0.01 * step**2)
    far, spread = _rounding_moments(c, steps, np.array([step]))
    np.testing.assert_allclose(far, 0.0, atol=1e-6 * step)
    np.testing.assert_allclose(spread, step**2 / 12.0 + step**2, rtol=1e-6)


@pytest.mark.parametrize("quality", [50, 75])
def test_the_noise_under_a_jpeg_is_read_from_its_residuals_and_its_rounding(
    quality: int,
) -> None:
    """A decoded block's error holds the noise and the rounding together, and the rounding
    takes noise off as well as adding error: the residuals' RMS is not the noise. Blocks of
    blurred edges at every angle, noise of 3 grey levels, rounded at JPEG quality 50 and 75:
    the sigma that :func:`posekit.refine._noise_before_rounding` reads from the decoded
    error's RMS was 2.98 and 2.99, where the RMS itself is 4.24 and 3.26."""
    from posekit.jpeg import _BLOCK_DCT, dct_blocks, ijg_table
    from posekit.refine import _noise_before_rounding

    rng = np.random.default_rng(2)
    y, x = np.mgrid[0:8, 0:8] - 3.5
    blocks = []
    for angle in np.linspace(0.0, np.pi, 40, endpoint=False):
        offset = rng.uniform(-3.0, 3.0)
        distance = x * np.cos(angle) + y * np.sin(angle) - offset
        blocks.append(40.0 + 170.0 / (1.0 + np.exp(-distance / 0.6)))
    clean = np.array(blocks)
    c = dct_blocks(clean - 128.0)
    steps = np.broadcast_to(ijg_table(quality), c.shape)
    noisy = dct_blocks(clean + rng.normal(0.0, 3.0, (200, *clean.shape)) - 128.0)
    decoded = steps * np.round(noisy / steps)
    error = (decoded - c).reshape(200, -1, 64) @ _BLOCK_DCT  # in pixels
    rms = np.sqrt(np.mean(error**2))
    read = _noise_before_rounding(
        c,
        steps,
        np.zeros(len(c), dtype=np.intp),
        np.array([rms]),
        np.repeat(np.arange(len(c)), 64),
        np.tile(np.arange(64), len(c)),
    )[0]
    assert abs(read - 3.0) < 0.1 and abs(rms - 3.0) > 2.0 * abs(read - 3.0), (read, rms)


def test_the_sharpened_edge_models_derivatives_are_its_own() -> None:
    """The edge model with a camera's halos (``posekit.refine._Sharpening``: each step
    ``(1 + a) Phi(w) - a Phi(r w)``), with the data cells' and the quiet zone's steps and a
    lens's stretch of the width, has the Jacobian its values have: central differences of
    ``_evaluate`` agree with ``_jacobian`` to 1 % of each parameter's largest derivative."""
    from posekit import refine

    rng = np.random.default_rng(4)
    edge = np.repeat(np.arange(2), 90)
    layout = refine._Layout.of(edge, 2)
    n = len(edge)
    x, y = rng.uniform(-3.0, 3.0, n), rng.uniform(-8.0, 8.0, n)
    tau = y / 8.0
    bits, depth = rng.uniform(0.0, 1.0, n), np.full(n, 3.2)
    outer, reach = (rng.uniform(size=n) < 0.5).astype(float), np.full(n, 3.0)
    widen = 1.0 + 0.1 * tau
    mask, values, tau_p, x_p, y_p = layout.padded(rng.uniform(20.0, 230.0, n), tau, x, y)
    _, bits_p, depth_p, outer_p, reach_p, widen_p, amount, reach2 = layout.padded(
        bits, depth, outer, reach, widen, np.full(n, 1.3), np.full(n, 1.0)
    )
    px = refine._Pixels(
        mask,
        values,
        tau_p,
        x_p,
        y_p,
        refine._Neighbours(bits_p, depth_p, outer_p, reach_p),
        np.where(mask > 0, widen_p, 1.0).astype(np.float32),
        sharpening=refine._Sharpening(amount, reach2),
    )
    params = np.array(
        [
            [0.05, 0.3, 40.0, 2.0, 150.0, -5.0, 0.7, -60.0],
            [-0.1, -0.2, 30.0, -3.0, 170.0, 4.0, 0.5, 40.0],
        ]
    )
    state = refine._evaluate(params, layout.owner, layout.first_block, px)
    J = np.zeros((len(layout.owner), refine._N, refine._BLOCK), np.float32)
    J[:, refine._A0], J[:, refine._A1] = px.mask, px.tau
    refine._jacobian(params, layout.owner, px, state, J)
    for k, h in enumerate((1e-3, 1e-3, 1e-2, 1e-2, 1e-2, 1e-2, 1e-3, 1e-2)):
        moved = []
        for sign in (1.0, -1.0):
            shifted = params.copy()
            shifted[:, k] += sign * h
            moved.append(refine._evaluate(shifted, layout.owner, layout.first_block, px).residual)
        numeric = -(moved[0].astype(np.float64) - moved[1]) / (2.0 * h)
        scale = np.abs(numeric).max()
        assert np.abs(J[:, k] - numeric).max() <= 0.01 * scale, k


def test_a_cameras_sharpening_is_found_and_its_halos_fitted(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A camera's sharpening puts a halo on both sides of each step, which a small tag's
    band holds for its cells' steps too: fitted without them, a tag of the `photo` renders
    (halos of 4-17 % of the step) comes out too large or too small, by up to 0.1 px a corner,
    and its covariance does not hold it. posekit finds each image's amount on two of its tags
    (``posekit.refine._image_sharpening``) and fits the sharpened images' sides again with
    their halos. On these 20 `photo` scenes it finds 15 of the 17 with refined tags sharpened
    (amounts 1.0-2.0), and the corner error median goes from 0.032 to 0.028 px, its 95th
    percentile from 0.112 to 0.052 px, and the corners' chi-square per degree of freedom from
    1.80 to 1.06."""
    from data_synth.evaluate import corner_chi2, detector_for, match_detections
    from data_synth.presets import make_scenes
    from data_synth.render import render_scene
    from posekit import refine

    scenes = [(render_scene(spec), spec) for spec in make_scenes("photo", 20, seed=0)]
    amounts: list[float] = []
    found = refine._image_sharpening

    def spied(*args: object) -> tuple[npt.NDArray[np.float64], list]:
        out = found(*args)  # type: ignore[arg-type]
        amounts.extend(out[0].tolist())
        return out

    def measured() -> tuple[float, float, float]:
        errors, chi2 = [], []
        for (image, truths), spec in scenes:
            camera = spec.camera.to_camera(spec.width, spec.height)
            for m in match_detections(detector_for(truths, camera).detect(image), truths)[0]:
                d = m.detection
                if d is not None and d.refined and m.truth.visible_fraction >= 1:
                    errors.append(float(np.sqrt(np.mean(np.square(m.corner_errors)))))
                    chi2.append(corner_chi2(m, camera))
        assert len(errors) >= 40
        return float(np.median(errors)), float(np.percentile(errors, 95)), float(np.nanmean(chi2))

    monkeypatch.setattr(refine, "_image_sharpening", spied)
    median, p95, chi2 = measured()
    assert sum(a > 0.5 for a in amounts) >= 15 and max(amounts) <= 2.0, amounts
    monkeypatch.setattr(refine, "_image_sharpening", lambda *args: (np.zeros(1), []))
    plain = measured()
    assert median < 0.92 * plain[0] and p95 < 0.6 * plain[1], (median, p95, plain)
    assert 0.8 <= chi2 <= 1.25 and plain[2] > 1.5, (chi2, plain)


@pytest.mark.parametrize("preset", ["standard", "jpeg", "small", "noisy"])
def test_an_image_its_camera_did_not_sharpen_keeps_its_plain_fit(preset: str) -> None:
    """JPEG's ringing and noise look a little like halos to the fit, but an amount of 1 takes
    2-3.4 % of the plain fit's squares off an unsharpened JPEG's sample (nothing off a raw
    image's; ``SHARPENING_GAIN`` is 10 %), against 18-42 % off a sharpened one: on these
    renders the default finds no sharpening, and its corners are the plain fit's."""
    from data_synth.evaluate import detector_for
    from data_synth.presets import make_scenes
    from data_synth.render import render_scene

    for spec in make_scenes(preset, 6, seed=3):
        image, truths = render_scene(spec)
        camera = spec.camera_model()
        found = detector_for(truths, camera).detect(image)
        plain = detector_for(truths, camera, sharpening=0).detect(image)
        assert [d.corners.tolist() for d in found] == [d.corners.tolist() for d in plain]


def test_a_sharpening_amount_is_checked() -> None:
    for bad in ("sharp", -0.5, float("nan"), 5.0, None, True):
        with pytest.raises(InvalidInputError, match="sharpening"):
            Detector(sharpening=bad)  # type: ignore[arg-type]
    assert Detector(sharpening="auto").sharpening is None
    assert Detector(sharpening="1.5").sharpening == 1.5


def test_a_raw_images_sample_is_not_tried_with_halos(monkeypatch: pytest.MonkeyPatch) -> None:
    """Before the halos are tried on an image's sample, its plain residuals must point to
    some (``posekit.refine._halo_score``, to first order; ``_HALO_POINTED``): on raw renders
    they point to -0.04-0.005 (`standard`), so no fit with halos runs, and on the sharpened
    `photo` ones to 0.046-0.36, so every image is tried. The search then costs 1.15x the
    plain fit's time on `standard` instead of 1.38x (bench/accuracy.py, `posekit sharp0`)."""
    from data_synth.evaluate import detector_for
    from data_synth.presets import make_scenes
    from data_synth.render import render_scene
    from posekit import refine

    tried: list[int] = []
    fit_edges = refine._fit_edges

    def spied(*args: Any, **kwargs: Any) -> Any:
        sharpening = args[8] if len(args) > 8 else kwargs.get("sharpening")
        tried.append(int(sharpening is not None))
        return fit_edges(*args, **kwargs)

    monkeypatch.setattr(refine, "_fit_edges", spied)
    for preset, expected in (("standard", 0), ("photo", 1)):
        for spec in make_scenes(preset, 4, seed=5):
            image, truths = render_scene(spec)
            tried.clear()
            detector_for(truths, spec.camera_model()).detect(image)
            if len(tried) > 1 or expected == 0:
                assert max(tried[1:], default=0) == expected, (preset, tried)
