"""Calibration files as each tool writes them (tests/data/cameras/README.md gives the source
of every sample), refusals, and parsers that give only posekit's errors whatever the bytes."""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from posekit import Camera, CameraFileError, Layout, LayoutError

DATA = Path(__file__).parent / "data" / "cameras"
ROOT = Path(__file__).resolve().parents[1]

#: file -> (fx, fy, cx, cy, distortion, width, height, model), as the tool wrote them.
EXPECTED = {
    "out_camera_data_2.4.xml": (
        657.46697944293521,
        657.46697944293521,
        319.5,
        239.5,
        [-0.41802327176423804, 0.50715244063187526, 0, 0, -0.57843597214487474],
        640,
        480,
        "pinhole",
    ),
    "out_camera_data_fisheye.yml": (
        461.21578604562195,
        460.89962740398932,
        640.42031416432427,
        398.85215328716862,
        [-0.014219428384745125, 0.029218093563236513, -0.024614201364434003, 0.0058016316271669197],
        1280,
        800,
        "fisheye",
    ),
    "calibration_matrix.yaml": (
        532.7953656335683,
        532.9193197855498,
        342.45825159775045,
        233.90096748811826,
        [-0.2808635864521434, 0.025193767007004446, 0.0012166063216007823, -0.00013541637719036285]
        + [0.16347429574823262],
        None,
        None,
        "pinhole",
    ),
    "camchain.yaml#cam0": (
        458.654,
        457.296,
        367.215,
        248.375,
        [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05],
        752,
        480,
        "pinhole",
    ),
    "camchain.yaml#cam1": (
        457.587,
        456.134,
        379.999,
        255.238,
        [-0.28368365, 0.07451284, -0.00010473, -3.55590700e-05],
        752,
        480,
        "pinhole",
    ),
    "camchain_equidistant.yaml": (
        190.97847715128717,
        190.9733070521226,
        254.93170605935475,
        256.8974428996504,
        [0.0034823894022493434, 0.0007150348452162257, -0.0020532361418706202]
        + [0.00020293673591811182],
        512,
        512,
        "fisheye",
    ),
    "photonvision.json": (
        912.4321,
        911.8877,
        641.2249,
        362.9021,
        [0.0512, -0.0874, -0.0003, 0.0002, 0.0213, -0.0011, 0.0017, 0.0004],
        1280,
        720,
        "pinhole",
    ),
    "photonvision_2022.json": (
        325.4782289990506,
        324.88650396794645,
        161.16227748156365,
        126.84535212023526,
        [-0.42743921214881714, 0.18577548823718337, -0.0019772787780521733]
        + [-6.147030353048858e-4, 0.15962711883283534],
        320,
        240,
        "pinhole",
    ),
    "visp_camera.xml": (1089.9, 1090.1, 326.1, 230.5, [-0.196, 0, 0, 0], 640, 480, "pinhole"),
    "visp_camera.json": (1089.9, 1090.1, 326.1, 230.5, [-0.196, 0, 0, 0], None, None, "pinhole"),
    "visp_plain.json": (1129.0, 1130.6, 317.9, 229.1, [], None, None, "pinhole"),
}
#: OpenVINS's chain copies Kalibr's cam0.
EXPECTED["kalibr_imucam_chain.yaml"] = EXPECTED["camchain.yaml#cam0"]
#: The 4.x sample writes the same calibration as 2.4 did, under the new spellings.
EXPECTED["out_camera_data.yml"] = EXPECTED["out_camera_data_2.4.xml"]
ROS = (615.2, 615.9, 318.7, 241.3, [0.102, -0.211, 0.0011, -0.0007, 0.0], 640, 480, "pinhole")
for _name in (
    "ros_camera_info.yaml",
    "ros2_echo_camera_info.yaml",
    "rostopic_echo_camera_info.yaml",
):
    EXPECTED[_name] = ROS


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_each_tools_file_reads_as_the_tool_wrote_it(name: str) -> None:
    fx, fy, cx, cy, dist, width, height, model = EXPECTED[name]
    camera = Camera.from_file(
        f"{DATA / name.split('#')[0]}{'#' + name.split('#')[1] if '#' in name else ''}"
    )
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=float)
    np.testing.assert_allclose(camera.K, K, rtol=1e-15)
    np.testing.assert_allclose(camera.dist, dist, rtol=1e-15)
    assert (camera.width, camera.height, camera.model) == (width, height, model)


def test_the_tutorial_dump_keeps_its_distortion() -> None:
    """calibration_matrix.yaml's `dist_coeff` used to be read as zero distortion, silently."""
    camera = Camera.from_file(DATA / "calibration_matrix.yaml")
    assert camera.has_distortion and camera.dist[0] == pytest.approx(-0.2808635864521434)


def test_a_file_of_several_cameras_needs_a_name() -> None:
    with pytest.raises(CameraFileError, match=r"holds 2 cameras \(cam0, cam1\).*#NAME"):
        Camera.from_file(DATA / "camchain.yaml")
    with pytest.raises(CameraFileError, match=r"camera named 'cam7'; cameras: cam0, cam1"):
        Camera.from_file(f"{DATA / 'camchain.yaml'}#cam7")


def test_visp_kud_is_opencvs_k1() -> None:
    """ViSP projects u = u0 + px x (1 + kud r^2): OpenCV's model with k1 = kud. Its own file
    carries kdu, its fitted inverse x = (u - u0)(1 + kdu r_d^2) / px; undistorting with
    k1 = kud must agree with that inverse across the image, to what a one-term fit allows."""
    camera = Camera.from_file(DATA / "visp_camera.xml")
    px, py, u0, v0, kdu = 1089.9, 1090.1, 326.1, 230.5, 0.204
    u, v = np.meshgrid(np.linspace(0, 639, 9), np.linspace(0, 479, 7))
    pixels = np.stack([u.ravel(), v.ravel()], -1)
    xd, yd = (pixels[:, 0] - u0) / px, (pixels[:, 1] - v0) / py
    visp = np.stack([xd, yd], -1) * (1 + kdu * (xd**2 + yd**2))[:, None]
    ours = (camera.undistort_points(pixels) - [u0, v0]) / [px, py]
    shift = np.linalg.norm(visp - np.stack([xd, yd], -1), axis=1) * px
    gap = np.linalg.norm(visp - ours, axis=1) * px
    assert shift.max() > 5.0  # the corners move by pixels
    assert gap.max() < 0.08 * shift.max()  # measured: 0.60 px of 11.8 px (a one-term inverse)
    wrong = Camera.from_intrinsics(px, py, u0, v0, dist=[0.196, 0, 0, 0])  # the sign flipped
    wrong_gap = np.linalg.norm(
        visp - (wrong.undistort_points(pixels) - [u0, v0]) / [px, py], axis=1
    )
    assert (wrong_gap * px).max() > 10 * gap.max()


@pytest.mark.parametrize(
    ("name", "text", "message"),
    [
        ("omni.yaml", (DATA / "camchain_omni.yaml").read_text(), r"'cam0.camera_model'.*'omni'"),
        (
            "unknown_key.yaml",
            "camera_matrix: [600, 0, 320, 0, 600, 240, 0, 0, 1]\ndistortion: [0.1, 0.01, 0, 0]\n",
            r"key 'distortion': names a lens distortion posekit does not read",
        ),
        (
            "mrcal.json",
            json.dumps(
                {
                    "cameraIntrinsics": {
                        "rows": 3,
                        "cols": 3,
                        "data": [600, 0, 320, 0, 600, 240, 0, 0, 1],
                    },
                    "distCoeffs": {"rows": 1, "cols": 5, "data": [0, 0, 0, 0, 0]},
                    "lensmodel": "LENSMODEL_SPLINED_STEREOGRAPHIC",
                }
            ),
            r"key 'lensmodel': expected an OpenCV lens model",
        ),
        (
            "kalibr_fov.yaml",
            "cam0:\n  camera_model: pinhole\n  intrinsics: [1, 1, 1, 1]\n  distortion_model: fov\n"
            "  distortion_coeffs: [0.9]\n",
            r"'cam0.distortion_model': expected radtan, equidistant or none",
        ),
        (
            "visp_kb5.json",
            '{"model": "kannalaBrandtDistortion", "px": 1, "py": 1, "u0": 1, "v0": 1, '
            '"dist_coeffs": [1, 2, 3, 4, 5]}',
            r"expected 4 Kannala-Brandt coefficients, got 5",
        ),
        (
            "inf.yaml",
            "fx: 600\nfy: 600\ncx: 320\ncy: 240\nwidth: .inf\n",
            r"'width': expected a finite",
        ),
        ("infinity.json", '{"fx": 600, "fy": 600, "cx": 320, "cy": Infinity}', r"not valid JSON"),
        ("text.yaml", "fx: six hundred\nfy: 600\ncx: 320\ncy: 240\n", r"'fx': expected a number"),
        ("bool.yaml", "fx: true\nfy: 600\ncx: 320\ncy: 240\n", r"'fx': expected a number"),
        (
            "bad_fs.yml",
            "%YAML:1.0\n---\ncamera_matrix: !!opencv-matrix\n  rows: [\n",
            r"FileStorage",
        ),
        (
            "visp_bad.xml",
            "<root><camera><name>c</name><model><type>perspectiveProjWithDistortion</type>"
            "<px>1</px><py>1</py><u0>1</u0><v0>1</v0></model></camera></root>",
            r"'model.kud'",
        ),
        (
            "entities.xml",
            '<?xml version="1.0"?><!DOCTYPE r [<!ENTITY a "aaaa">]><r>&a;</r>',
            r"entities",
        ),
    ],
)
def test_what_posekit_cannot_read_right_is_refused_by_key(
    tmp_path: Path, name: str, text: str, message: str
) -> None:
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(CameraFileError, match=message) as caught:
        Camera.from_file(path)
    assert str(path) in str(caught.value)


def test_visp_xml_no_longer_crashes_filestorage(tmp_path: Path) -> None:
    """ViSP's XML used to go to cv2.FileStorage, which raised SystemError."""
    done = subprocess.run(
        [
            sys.executable,
            "-c",
            f"import posekit; print(posekit.Camera.from_file({str(DATA / 'visp_camera.xml')!r}))",
        ],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
    )
    assert done.returncode == 0 and "fx=1089.900" in done.stdout, done.stderr


def test_an_alias_bomb_is_refused_without_being_built(tmp_path: Path) -> None:
    lines = ['a0: &a0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    lines += [f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 9)}]" for i in range(1, 10)]
    bomb = "\n".join(lines) + "\nfx: *a9\n"
    for suffix, load in ((".yaml", Camera.from_file), (".yml", Layout.from_file)):
        path = tmp_path / f"bomb{suffix}"
        path.write_text(bomb)
        with pytest.raises((CameraFileError, LayoutError), match="alias bomb"):
            load(path)


def test_binary_oversized_and_non_utf8_files(tmp_path: Path) -> None:
    png = tmp_path / "camera.yaml"
    cv2.imwrite(str(tmp_path / "x.png"), np.zeros((8, 8), np.uint8))
    png.write_bytes((tmp_path / "x.png").read_bytes())
    with pytest.raises(CameraFileError, match="binary file"):
        Camera.from_file(png)
    latin = tmp_path / "latin.yaml"
    latin.write_bytes(b"fx: 600 # \xe9\n")
    with pytest.raises(CameraFileError, match="not UTF-8"):
        Camera.from_file(latin)
    big = tmp_path / "big.yaml"
    with big.open("wb") as stream:
        stream.truncate(33 << 20)
    with pytest.raises(CameraFileError, match="at most 32 MiB"):
        Camera.from_file(big)


# Fuzzing: whatever the bytes or the tree, only posekit's own errors come out. ----------------

CAMERA_KEYS = (
    "camera_matrix",
    "Camera_Matrix",
    "K",
    "k",
    "dist_coeff",
    "distortion_coefficients",
    "D",
    "d",
    "fx",
    "fy",
    "cx",
    "cy",
    "k1",
    "p2",
    "width",
    "image_Width",
    "height",
    "distortion_model",
    "model",
    "fisheye_model",
    "intrinsics",
    "camera_model",
    "distortion_coeffs",
    "resolution",
    "cam0",
    "cam1",
    "cameraIntrinsics",
    "distCoeffs",
    "cameraExtrinsics",
    "lensmodel",
    "px",
    "py",
    "u0",
    "v0",
    "kud",
    "kdu",
    "rows",
    "cols",
    "data",
    "type",
    "tags",
    "id",
    "size",
    "family",
    "center",
    "nose",
    "side",
    "board",
    "field",
    "bodies",
    "quat_xyzw",
    "abdfgh",
)
LEAVES = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(10**20), 10**20),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=8),
    st.sampled_from(
        ["radtan", "equidistant", "pinhole", "fisheye", "plumb_bob", "perspectiveWithDistortion"]
    ),
)
TREES = st.recursive(
    LEAVES,
    lambda children: st.one_of(
        st.lists(children, max_size=10),
        st.dictionaries(st.sampled_from(CAMERA_KEYS) | st.text(max_size=5), children, max_size=8),
    ),
    max_leaves=40,
)
FUZZ = settings(
    max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)


def _read_everything(path: Path) -> None:
    from posekit.errors import UsageError
    from posekit_cli.common import _read_sizes

    for read, error in ((Camera.from_file, CameraFileError), (Layout.from_file, LayoutError)):
        with contextlib.suppress(error):
            read(path)
    with contextlib.suppress(UsageError):
        _read_sizes(str(path))


@FUZZ
@given(data=st.binary(max_size=400), suffix=st.sampled_from([".yaml", ".yml", ".json", ".xml"]))
def test_random_bytes_give_only_posekit_errors(tmp_path: Path, data: bytes, suffix: str) -> None:
    path = tmp_path / f"fuzz{suffix}"
    path.write_bytes(data)
    _read_everything(path)


@FUZZ
@given(tree=TREES, form=st.sampled_from(["json", "yaml", "opencv"]))
def test_random_trees_give_only_posekit_errors(tmp_path: Path, tree: object, form: str) -> None:
    if form == "json":
        path = tmp_path / "fuzz.json"
        path.write_text(json.dumps(tree))
    else:
        path = tmp_path / "fuzz.yaml"
        text = yaml.safe_dump(tree)
        path.write_text(("%YAML:1.0\n---\n" + text) if form == "opencv" else text)
    _read_everything(path)
