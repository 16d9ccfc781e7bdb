"""Arguments shared by the commands, and turning them into library configuration."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from posekit.batch import ENGINES, DetectorConfig, warn_stderr
from posekit.camera import Camera
from posekit.camera_files import load_tree
from posekit.detect import REFINE_MODES
from posekit.errors import InvalidInputError, UsageError
from posekit.families import DICTIONARY_SUFFIXES, Family
from posekit.layout import Layout
from posekit.template import TEMPLATE_MAX_CELL_PX
from posekit.validation import check_positive

CAMERA_HELP = (
    "calibration file (docs/cameras.md: OpenCV YAML/XML/JSON and its calibration sample, ROS "
    "camera_info, Kalibr, PhotonVision, ViSP, ...); FILE#NAME picks one camera of several"
)


def add_detector_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "paths", nargs="+", metavar="PATH", help="images, folders, globs or video files"
    )
    parser.add_argument("--camera", metavar="FILE[#NAME]", help=CAMERA_HELP)
    parser.add_argument(
        "--fov",
        type=float,
        metavar="DEGREES",
        help="instead of --camera: an approximate camera per image from its size and this "
        "horizontal field of view. With neither, records carry corners only (pose: null)",
    )
    parser.add_argument(
        "--tag-size",
        type=float,
        metavar="METRES",
        help="side of the detection square (docs/conventions.md); without it (or --sizes), no pose",
    )
    parser.add_argument(
        "--sizes", metavar="FILE", help='YAML/JSON mapping of id (or "family:id") to size in metres'
    )
    parser.add_argument(
        "--layout",
        metavar="FILE",
        help="tag layout (docs/layouts.md): adds a camera record per image, a body record per body",
    )
    parser.add_argument(
        "--family",
        action="append",
        metavar="NAME",
        help="tag family (repeatable; default tag36h11), or a custom ArUco dictionary file "
        "as OpenCV writes it (tutorial_dict.yml; with --backend aruco)",
    )
    parser.add_argument("--backend", choices=("apriltag", "aruco"), default="apriltag")
    parser.add_argument(
        "--decimate",
        type=float,
        help="AprilTag quad decimation: 1, 1.5, 2, 3, ... (default 2). "
        "2 is 1.5-2.5x faster than 1 but loses small tags (sides under about 40 px); "
        "see the README's 'Speed and recall'",
    )
    parser.add_argument(
        "--aruco-corners",
        choices=("subpix", "apriltag", "contour", "none"),
        help="with --backend aruco, OpenCV's corner refinement (default subpix). apriltag "
        "(OpenCV's AprilTag quad fit) halves the board-fit error on the OpenCV ChArUco photos "
        "at 5x the detection time; see docs/conventions.md",
    )
    parser.add_argument(
        "--max-hamming",
        type=int,
        metavar="BITS",
        help="AprilTag bit errors corrected (default per family: 2; tag25h9 1; tagCircle21h7 "
        "and tag16h5 0, since they decode noise as tags above that)",
    )
    parser.add_argument(
        "--min-margin",
        type=float,
        metavar="MARGIN",
        help="AprilTag decision-margin floor (default per family: 0; tag16h5 25, tag25h9 5)",
    )
    parser.add_argument(
        "--keep-misread",
        action="store_true",
        help="keep detections of weak families (25 bits or fewer: 4x4 and 5x5 ArUco, tag16h5, "
        "tag25h9) whose quad a finer marker explains better, such as a tag36h11 tag decoded "
        "as DICT_4X4_1000, or that is no printed marker, such as a symbol whose strokes read "
        "as a code (refused by default)",
    )
    parser.add_argument(
        "--refine",
        choices=REFINE_MODES,
        default="edges",
        help="corner refinement: edges (fit each tag's four sides; the default), template "
        "(then also fit each small tag's whole printed image, cells under 6 px: corners about "
        "half as far off, at a few ms a tag), none (the backend's corners)",
    )
    parser.add_argument(
        "--template-cells",
        type=float,
        default=TEMPLATE_MAX_CELL_PX,
        metavar="PX",
        help="with --refine template, fit the tags whose cells are under PX px whole (default "
        "%(default)g; inf: every tag, about ten times the time)",
    )
    parser.add_argument(
        "--sharpening",
        metavar="auto|AMOUNT",
        help="how much the camera sharpened its images, as an unsharp mask's amount (halos "
        "on both sides of each edge): auto (the default) finds it in each image and fits the "
        "sharpened ones again with their halos; 0 looks for none (faster); see the README's "
        "'Speed and recall'",
    )
    parser.add_argument(
        "--no-refine",
        action="store_true",
        help="the same as --refine none",
    )
    parser.add_argument(
        "--workers",
        type=int,
        metavar="N",
        help="parallel worker processes (default: CPUs); with --engine dask and no --scheduler, "
        "the LocalCluster's",
    )
    parser.add_argument(
        "--engine",
        choices=ENGINES,
        help="where the work runs: local (this machine's processes; the default) or dask (a "
        "Dask cluster, pip install 'posekit[dask]'; docs/scale.md)",
    )
    parser.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="with --engine dask (implied): join the running cluster of this scheduler "
        "(tcp://HOST:8786) instead of starting a LocalCluster",
    )
    parser.add_argument(
        "--ship-bytes",
        action="store_true",
        help="with --engine dask: send each image's bytes to the workers (for workers that do "
        "not see the input files); annotated images come back the same way",
    )
    parser.add_argument("--recursive", action="store_true", help="descend into subfolders")
    parser.add_argument(
        "--every", type=int, default=1, metavar="K", help="for videos, every K-th frame"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar and no summary")
    parser.add_argument("--force", action="store_true", help="overwrite existing output")


def _family(value: str) -> str | Family:
    """A family name, or the family of a dictionary file (by its suffix)."""
    if Path(value).suffix.lower() in DICTIONARY_SUFFIXES:
        return Family.from_dictionary_file(value)
    return value


def _read_sizes(path: str) -> dict[Any, float]:
    file = Path(path)
    data = load_tree(file, "sizes", UsageError)
    if not isinstance(data, dict):
        raise UsageError(f"{file}: expected a mapping of id to size, got {type(data).__name__}.")
    sizes: dict[Any, float] = {}
    for key, value in data.items():
        text = str(key)
        try:
            size = check_positive(value, f"size of {key!r}")
            if ":" in text:
                family, marker = text.split(":", 1)
                sizes[(family, int(marker))] = size
            else:
                sizes[int(text)] = size
        except (ValueError, InvalidInputError) as exc:
            raise UsageError(
                f"{file}: key {key!r}: expected an id or family:id with a size, got {value!r}."
            ) from exc
    return sizes


def _check_counts(args: argparse.Namespace) -> None:
    if args.every < 1:
        raise UsageError(f"--every: expected an integer >= 1, got {args.every}.")
    if args.workers is not None and args.workers < 1:
        raise UsageError(f"--workers: expected an integer >= 1, got {args.workers}.")


def engine_options(args: argparse.Namespace) -> dict[str, Any]:
    """The batch call's engine arguments: ``--engine``, ``--scheduler``, ``--ship-bytes``."""
    engine = args.engine or ("dask" if args.scheduler is not None else "local")
    if engine != "dask":
        for flag, value in (("--scheduler", args.scheduler), ("--ship-bytes", args.ship_bytes)):
            if value:
                raise UsageError(f"{flag} applies to --engine dask only.")
    return {"engine": engine, "scheduler": args.scheduler, "ship_bytes": args.ship_bytes}


def detector_config(args: argparse.Namespace) -> DetectorConfig:
    _check_counts(args)
    if args.camera is not None and args.fov is not None:
        raise UsageError("--camera and --fov: expected one of them, got both.")
    camera = Camera.from_file(args.camera) if args.camera is not None else None
    if args.fov is not None:
        if not 0.0 < args.fov < 180.0:
            raise UsageError(f"--fov: expected degrees in (0, 180), got {args.fov:g}.")
        warn_stderr(
            f"warning: approximate camera from --fov {args.fov:g}, per image size (square "
            "pixels, centred, no distortion): poses are approximate"
        )
    options: dict[str, Any] = {}
    # Backend options: (flag, its argparse name, the backend's option, that backend).
    for flag, name, key, backend in (
        ("--decimate", "decimate", "decimate", "apriltag"),
        ("--max-hamming", "max_hamming", "max_hamming", "apriltag"),
        ("--min-margin", "min_margin", "min_margin", "apriltag"),
        ("--aruco-corners", "aruco_corners", "corner_refinement", "aruco"),
    ):
        value = getattr(args, name)
        if value is not None:
            if args.backend != backend:
                raise UsageError(f"{flag} applies to the {backend} backend only.")
            options[key] = value
    if args.keep_misread:
        options["refuse_misread"] = False
    if args.sharpening is not None:
        options["sharpening"] = args.sharpening
    layout = Layout.from_file(args.layout) if args.layout else None
    if layout is not None and camera is None and args.fov is None:
        raise UsageError("--layout needs a camera: pass --camera FILE (or --fov DEGREES).")
    # A layout's tags have their sizes; a sizes file may still override them.
    sizes: dict[Any, float] = {t.key: t.size for t in layout} if layout is not None else {}
    sizes.update(_read_sizes(args.sizes) if args.sizes else {})
    families = tuple(_family(value) for value in args.family or ())
    if layout is not None and not families:
        families = tuple(sorted({tag.family for tag in layout}))
    return DetectorConfig(
        families=families or ("tag36h11",),
        backend=args.backend,
        camera=camera,
        hfov_deg=args.fov,
        tag_size=args.tag_size,
        tag_sizes=sizes or None,
        refine="none" if args.no_refine else args.refine,
        template_max_cell_px=args.template_cells,
        options=options,
        layout=layout,
    )
