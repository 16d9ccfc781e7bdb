"""Annotation: labels placed so that they never overlap each other or leave the image."""

from __future__ import annotations

import numpy as np

from data_synth.presets import make_scenes
from data_synth.render import render_scene
from posekit import Detector
from posekit.draw import _scale, annotate, place_labels


def test_labels_never_overlap_nor_leave_the_image() -> None:
    (spec,) = make_scenes("crowded", 1, seed=4)
    image, truth = render_scene(spec)
    camera = spec.camera_model()
    detections = Detector(["tag36h11"], camera=camera, tag_size=truth[0].size).detect(image)
    assert len(detections) >= 10
    drawn = annotate(image, detections, camera)
    assert drawn.shape[:2] == image.shape[:2]
    thickness, font = _scale(drawn)
    labels = [([f"{d.id} {d.center[0]:.2f} m th 10 ph 20 ps 30 deg", f"{d.id}"], d.corners)
              for d in detections]  # fmt: skip
    placed = place_labels(labels, drawn.shape, font, thickness)
    boxes = [p[2] for p in placed if p is not None]
    assert len(boxes) >= len(detections) // 2
    height, width = drawn.shape[:2]
    for i, a in enumerate(boxes):
        assert 0 <= a[0] < a[2] < width and 0 <= a[1] < a[3] < height
        for b in boxes[i + 1 :]:
            assert not (a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3])


def test_a_label_that_fits_nowhere_is_shortened_then_dropped() -> None:
    corners = np.array([[2.0, 2.0], [12.0, 2.0], [12.0, 12.0], [2.0, 12.0]])
    labels = [(["a very long label that cannot fit", "7"], corners)] * 3
    placed = place_labels(labels, (40, 40), 0.4, 1)
    assert placed[0] is not None and placed[0][0] == "7"
    assert None in placed  # no room left for the third
