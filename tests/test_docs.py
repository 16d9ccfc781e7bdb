"""The README's Python examples and every docstring example run, with their outputs checked."""

from __future__ import annotations

import doctest
import importlib
import pkgutil
from pathlib import Path

import cv2
import pytest
import yaml

import data_synth
import posekit
from tests.conftest import board, render_layout

README = Path(__file__).resolve().parents[1] / "README.md"
FLAGS = doctest.NORMALIZE_WHITESPACE | doctest.ELLIPSIS
MODULES = sorted(
    info.name
    for package in (posekit, data_synth)
    for info in pkgutil.walk_packages(package.__path__, f"{package.__name__}.")
)


def test_readme_examples_hold(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The README's files, made here: a rendered photo of a six-tag board, its camera and its
    layout."""
    layout = board()
    image, camera = render_layout(layout)
    cv2.imwrite(str(tmp_path / "photo.png"), image)
    camera.to_file(tmp_path / "camera.yaml")
    (tmp_path / "room.yaml").write_text(yaml.safe_dump(layout.as_dict()))
    monkeypatch.chdir(tmp_path)
    result = doctest.testfile(
        str(README), module_relative=False, optionflags=FLAGS, globs={"frames": [image, image]}
    )
    assert result.failed == 0
    assert result.attempted >= 20  # every example in both blocks ran


@pytest.mark.parametrize("module", MODULES)
def test_docstring_examples_hold(module: str) -> None:
    result = doctest.testmod(importlib.import_module(module), optionflags=FLAGS)
    assert result.failed == 0


def test_docstrings_do_hold_examples() -> None:
    attempted = sum(
        doctest.testmod(importlib.import_module(m), optionflags=FLAGS, report=False).attempted
        for m in MODULES
    )
    assert attempted >= 9
