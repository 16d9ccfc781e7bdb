"""Datasets on disk: ``images/*.png``, ``camera.yaml`` and ``truth.jsonl`` (docs/output.md)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from data_synth.presets import get_preset, make_scenes
from data_synth.render import TagTruth, render_scene
from data_synth.room import room_specs
from data_synth.sequence import sequence_specs
from data_synth.spec import SceneSpec
from posekit.errors import OutputExistsError, PosekitError
from posekit.transform import Transform

__all__ = [
    "TruthImage",
    "dataset_specs",
    "read_truth",
    "read_walk",
    "write_dataset",
    "write_room",
    "write_sequence",
]

#: A room's true layout and its walk, beside truth.jsonl (``write_room``).
ROOM_LAYOUT = "truth_layout.yaml"
ROOM_WALK = "walk.jsonl"
#: ... and the tags' sizes, as ``--sizes`` reads them.
ROOM_SIZES = "sizes.yaml"


@dataclass(frozen=True)
class TruthImage:
    """One line of ``truth.jsonl``."""

    image: str
    preset: str
    tags: tuple[TagTruth, ...]
    camera: dict[str, Any]
    #: The frame index in a sequence (``posekit synth --sequence``); None for scenes.
    frame: int | None = None


def dataset_specs(preset: str, scenes: int, seed: int = 0) -> list[SceneSpec]:
    """The scenes ``posekit synth`` renders for (preset, scenes, seed).

    All scenes of a preset share one camera (the first scene's), so that one ``camera.yaml``
    describes the folder.
    """
    get_preset(preset)
    if scenes < 1:
        raise PosekitError(f"Expected scenes to be at least 1, got {scenes}.")
    specs = make_scenes(preset, scenes, seed)
    shared = _camera_dict(specs[0].camera)
    return [SceneSpec.from_dict({**_spec_dict(s), "camera": shared}) for s in specs]


def write_dataset(
    *, out: str | Path, preset: str, scenes: int, seed: int = 0, force: bool = False
) -> Path:
    """Render ``scenes`` scenes of ``preset`` into ``out``; return the truth file's path.

    The scenes are :func:`dataset_specs`'s. Deterministic: one seed gives byte-identical files.
    """
    specs = dataset_specs(preset, scenes, seed)
    return _write(Path(out), specs, preset, seed, force, frames=False)


def write_sequence(
    *, out: str | Path, kind: str, frames: int, seed: int = 0, force: bool = False
) -> Path:
    """Render the ``frames`` frames of a sequence (:mod:`data_synth.sequence`) into ``out``.

    As :func:`write_dataset`, and each truth line carries its ``frame`` index; a frame where
    the tag is out of view has an image and no tags. Returns the truth file's path.
    """
    specs = sequence_specs(kind, frames, seed)
    return _write(Path(out), specs, kind, seed, force, frames=True)


def write_room(
    *,
    out: str | Path,
    views: int,
    seed: int = 0,
    walk_seed: int | None = None,
    noise_seed: int | None = None,
    force: bool = False,
) -> Path:
    """Render a walk through a room (:mod:`data_synth.room`) into ``out``.

    As :func:`write_dataset` (each truth line's ``frame`` is the view's index), and beside it
    ``truth_layout.yaml`` (the room's true layout, posekit's layout format), ``sizes.yaml``
    (each tag's size, for ``--sizes``) and ``walk.jsonl`` (each view's image and
    ``cam2world``). Returns the truth file's path.
    """
    room, specs = room_specs(views, seed, walk_seed=walk_seed, noise_seed=noise_seed)
    folder = Path(out)
    path = _write(folder, specs, "room", seed, force, frames=True)
    (folder / ROOM_LAYOUT).write_text(yaml.safe_dump(room.layout.as_dict(), sort_keys=False))
    sizes = {f"{tag.family}:{tag.id}": tag.size for tag in room.layout}
    (folder / ROOM_SIZES).write_text(yaml.safe_dump(sizes, sort_keys=False))
    lines = [
        json.dumps(
            {
                "frame": view,
                "image": f"images/room_{seed:04d}_{view:05d}.png",
                "cam2world": {"R": cam2world.R.tolist(), "t": cam2world.t.tolist()},
            }
        )
        for view, cam2world in enumerate(room.cam2world)
    ]
    (folder / ROOM_WALK).write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def read_walk(folder: str | Path) -> list[tuple[str, Transform]]:
    """A room folder's views: (image, ``cam2world``), in walk order."""
    path = Path(folder) / ROOM_WALK
    if not path.is_file():
        raise PosekitError(f"{path}: no such file; is {folder} a room made by posekit synth?")
    out = []
    for line in path.read_text(encoding="utf-8").splitlines():
        entry = json.loads(line)
        out.append((entry["image"], Transform(entry["cam2world"]["R"], entry["cam2world"]["t"])))
    return out


def _write(
    folder: Path, specs: list[SceneSpec], label: str, seed: int, force: bool, *, frames: bool
) -> Path:
    truth_path = folder / "truth.jsonl"
    if truth_path.exists() and not force:
        raise OutputExistsError(f"{truth_path}: already exists.")
    (folder / "images").mkdir(parents=True, exist_ok=True)
    specs[0].camera_model().to_file(folder / "camera.yaml")
    lines = []
    for i, spec in enumerate(specs):
        image, truths = render_scene(spec)
        name = f"images/{label}_{seed:04d}_{i:05d}.png"
        # OpenCV's default compression: 12-17 ms and 0.55 MB a 1280x720 render (level 6: 63-73).
        if not cv2.imwrite(str(folder / name), image):
            raise PosekitError(f"{folder / name}: could not write the image.")
        line: dict[str, Any] = {
            "image": name,
            "preset": label,
            "camera": _camera_dict(spec.camera),
            "tags": [t.as_dict() for t in truths],
        }
        if frames:
            line["frame"] = i
        lines.append(json.dumps(line, sort_keys=True))
    truth_path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return truth_path


def _spec_dict(spec: SceneSpec) -> dict[str, Any]:
    result: dict[str, Any] = json.loads(spec.to_json())
    return result


def _camera_dict(camera: Any) -> dict[str, Any]:
    return {
        "fx": camera.fx,
        "fy": camera.fy,
        "cx": camera.cx,
        "cy": camera.cy,
        "dist": list(camera.dist),
        "model": camera.model,
    }


def _tag_from_dict(data: dict[str, Any], where: str) -> TagTruth:
    try:
        R = np.array(data["tag2cam"]["R"], dtype=np.float64).reshape(3, 3)
        t = np.array(data["tag2cam"]["t"], dtype=np.float64).reshape(3)
        return TagTruth(
            family=str(data["family"]),
            id=int(data["id"]),
            size=float(data["size"]),
            R=R,
            t=t,
            corners=np.array(data["corners"], dtype=np.float64).reshape(4, 2),
            visible_fraction=float(data.get("visible_fraction", 1.0)),
            nose=np.array(data["nose"], dtype=np.float64).reshape(3),
            side=np.array(data["side"], dtype=np.float64).reshape(3),
            abdfgh=np.array(data["abdfgh"], dtype=np.float64).reshape(6),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise PosekitError(f"{where}: a tag does not parse ({type(exc).__name__}: {exc}).") from exc


def read_truth(folder: str | Path) -> list[TruthImage]:
    """Read ``folder/truth.jsonl``; a line that does not parse is an error naming it."""
    path = Path(folder) / "truth.jsonl"
    if not path.is_file():
        raise PosekitError(f"{path}: no such file; is {folder} a folder made by posekit synth?")
    out = []
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        if not line.strip():
            continue
        where = f"{path}:{number}"
        try:
            data = json.loads(line)
        except json.JSONDecodeError as exc:
            raise PosekitError(f"{where}: not valid JSON ({exc.msg}).") from exc
        if not isinstance(data, dict) or "image" not in data or "tags" not in data:
            raise PosekitError(f"{where}: expected an object with 'image' and 'tags'.")
        out.append(
            TruthImage(
                image=str(data["image"]),
                preset=str(data.get("preset", "unknown")),
                tags=tuple(_tag_from_dict(t, where) for t in data["tags"]),
                camera=data.get("camera", {}),
                frame=None if data.get("frame") is None else int(data["frame"]),
            )
        )
    return out
