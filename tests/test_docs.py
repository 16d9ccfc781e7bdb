"""The README's Python examples and every docstring example run, with their outputs checked."""

from __future__ import annotations

import doctest
import importlib
import inspect
import pkgutil
from pathlib import Path
from typing import Any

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


def _public_callables() -> list[tuple[str, object]]:
    out: list[tuple[str, object]] = []
    for name in posekit.__all__:
        obj = getattr(posekit, name)
        if inspect.isfunction(obj):
            out.append((name, obj))
        elif inspect.isclass(obj) and obj.__module__.startswith("posekit"):
            for attr, value in vars(obj).items():
                function = getattr(value, "__func__", value)  # classmethods, staticmethods
                if not attr.startswith("_") and inspect.isfunction(function):
                    out.append((f"{name}.{attr}", function))
    return out


@pytest.mark.parametrize(("name", "function"), _public_callables())
def test_every_public_function_documents_its_parameters_and_result(
    name: str, function: Any
) -> None:
    doc = inspect.getdoc(function) or ""
    signature = inspect.signature(function)
    takes = [p for p in signature.parameters if p not in ("self", "cls")]
    if takes:
        assert "Parameters\n----------" in doc, name
    if signature.return_annotation not in (None, "None", inspect.Signature.empty):
        assert "Returns\n-------" in doc, name
