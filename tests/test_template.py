"""The whole-tag template fit (``posekit.template``, ``Detector(refine="template")``), against
rendered ground truth."""

from __future__ import annotations

import math
import sys
from functools import cache
from typing import Any

import apriltag
import numpy as np
import pytest

import posekit
import posekit.template as template
from data_synth.dataset import dataset_specs
from data_synth.evaluate import detector_for, match_detections
from data_synth.render import TagTruth, render_scene
from posekit.backends.apriltag import from_library
from posekit.families import get_family, printed_cells
from posekit.image import to_gray


@cache
def _scenes(preset: str, count: int, seed: int) -> tuple[list[np.ndarray], list[list[TagTruth]]]:
    rendered = [render_scene(spec) for spec in dataset_specs(preset, count, seed)]
    return [to_gray(image) for image, _ in rendered], [truth for _, truth in rendered]


def _errors_by_tag(
    preset: str, count: int, seed: int, run: object
) -> dict[tuple[int, int], list[float]]:
    """Corner errors (px) per (scene, tag id) of the tags fully in view that ``run`` finds."""
    images, truths = _scenes(preset, count, seed)
    out: dict[tuple[int, int], list[float]] = {}
    for k, (gray, truth) in enumerate(zip(images, truths, strict=True)):
        found, _ = match_detections(run(gray), truth)  # type: ignore[operator]
        for m in found:
            if m.detection is not None and m.truth.visible_fraction >= 1.0:
                out[(k, m.truth.id)] = list(m.corner_errors)
    return out


def _detector(preset: str, count: int, seed: int, **options: Any) -> posekit.Detector:
    _, truths = _scenes(preset, count, seed)
    camera = dataset_specs(preset, 1, seed)[0].camera_model()
    return detector_for([t for ts in truths for t in ts], camera, **options)


def _cells(family: str, marker_id: int) -> np.ndarray:
    cells = printed_cells(family, marker_id)
    assert cells is not None
    return cells


def _median_on(errors: dict[tuple[int, int], list[float]], keys: set[tuple[int, int]]) -> float:
    return float(np.median([e for k in keys for e in errors[k]]))


@pytest.mark.parametrize("refine", ["edges", "template"])
@pytest.mark.parametrize("preset", ["small", "far"])
def test_corners_beat_the_library_at_decimation_1_on_small_tags(preset: str, refine: str) -> None:
    """Issue 12, item 3: on the tags both find, at most 0.8x the library's decimation-1 corner
    error (its half-pixel offset removed), with the default edge fit and with the template
    fit. The edge fit on these 12 scenes: 0.61x on ``small`` and 0.54x on ``far`` with the
    sides sharing their tag's levels, 0.90x and 0.70x with each side's own
    (``posekit.refine.POOL_LEVELS``)."""
    library = apriltag.apriltag("tag36h11", decimate=1.0)

    def bare(gray: np.ndarray) -> list[posekit.Detection]:
        return [from_library(det, "tag36h11") for det in library.detect(gray)]

    ours = _errors_by_tag(preset, 12, 0, _detector(preset, 12, 0, refine=refine).detect)
    theirs = _errors_by_tag(preset, 12, 0, bare)
    common = ours.keys() & theirs.keys()
    assert len(common) >= 25
    ratio = _median_on(ours, common) / _median_on(theirs, common)
    assert ratio <= 0.8, f"{preset}, {refine}: {ratio:.3f} of the library's decimation-1 error"


def test_the_template_fit_beats_the_edge_fit_on_small_tags() -> None:
    """0.028 against 0.046 px (median, measured); against 0.063 px before the edge fit's
    sides shared their tag's levels."""
    edges = _errors_by_tag("small", 12, 0, _detector("small", 12, 0).detect)
    whole = _errors_by_tag("small", 12, 0, _detector("small", 12, 0, refine="template").detect)
    common = edges.keys() & whole.keys()
    assert len(common) >= 25
    assert _median_on(whole, common) <= 0.7 * _median_on(edges, common)


def test_a_sheared_tags_correlated_blur_is_modelled(monkeypatch: pytest.MonkeyPatch) -> None:
    """Steep views shear the cells; the blur's u and v are then correlated, and the product of
    the two blurred intervals leaves the corners up to 0.05 px off (the tetrachoric terms)."""
    images, truths = _scenes("oblique", 6, 3)
    jobs = []
    for gray, truth in zip(images, truths, strict=True):
        for t in truth:
            if t.visible_fraction >= 1.0:
                jobs.append((gray, t))
    assert len(jobs) >= 8

    def rms_error() -> float:
        errors = []
        for gray, t in jobs:
            start = t.corners + np.array([0.15, -0.1])
            fit = template.fit_template(gray, start, _cells(t.family, t.id), 8)
            if fit.ok:
                errors.append(np.linalg.norm(fit.corners - t.corners, axis=1))
        return float(np.sqrt(np.mean(np.square(errors))))

    modelled = rms_error()
    monkeypatch.setattr(template, "_SHEAR_TERMS", 0)
    product_only = rms_error()
    assert modelled < 0.7 * product_only, (modelled, product_only)


def test_the_fits_covariance_matches_its_errors() -> None:
    """On noise-only renders (``far``: white noise, no JPEG), the corners' chi-square per
    degree of freedom against the truth, under the reported covariance, is about 1."""
    images, truths = _scenes("far", 16, 5)
    chi2 = []
    for gray, truth in zip(images, truths, strict=True):
        visible = [t for t in truth if t.visible_fraction >= 1.0]
        fits = template.fit_templates(
            gray,
            [t.corners + 0.1 for t in visible],
            [_cells(t.family, t.id) for t in visible],
            [8] * len(visible),
        )
        for t, fit in zip(visible, fits, strict=True):
            if fit.ok and fit.covariance is not None:
                e = (fit.corners - t.corners).reshape(8)
                chi2.append(e @ np.linalg.solve(fit.covariance, e) / 8)
    assert len(chi2) >= 20
    assert 0.7 <= np.median(chi2) / 0.918 <= 1.4, np.median(chi2) / 0.918


def test_a_tag_its_printed_image_does_not_explain_is_refused() -> None:
    images, truths = _scenes("small", 4, 0)
    gray, t = images[0], next(t for t in truths[0] if t.visible_fraction >= 1.0)
    cells = _cells(t.family, t.id)
    good = template.fit_template(gray, t.corners, cells, 8)
    assert good.ok and np.abs(good.corners - t.corners).max() < 0.2
    other = _cells(t.family, (t.id + 1) % 587)
    wrong = template.fit_template(gray, t.corners, other, 8)
    assert not wrong.ok and wrong.rms_share > template.MAX_RMS_SHARE
    np.testing.assert_array_equal(wrong.corners, t.corners)
    covered = gray.copy()
    centre = t.corners.mean(0).astype(int)
    side = int(np.linalg.norm(t.corners[1] - t.corners[0]) / 2)
    covered[centre[1] - side : centre[1] + side, centre[0] : centre[0] + side] = 30
    assert not template.fit_template(covered, t.corners, cells, 8).ok


def test_quads_at_and_past_the_image_edge_do_not_crash() -> None:
    gray = np.full((60, 80), 128, np.uint8)
    cells = _cells("tag36h11", 0)
    quads = [
        np.array([[-30.0, -30], [-10, -30], [-10, -10], [-30, -10]]),  # wholly outside
        np.array([[70.0, 50], [90, 50], [90, 70], [70, 70]]),  # mostly outside
        np.array([[10.0, 10], [30, 10], [30, 30], [10, 30]]),  # a flat image: no tag
    ]
    fits = template.fit_templates(gray, quads, [cells] * 3, [8] * 3)
    assert [f.ok for f in fits] == [False, False, False]
    assert template.fit_templates(gray, [], [], []) == []
    with pytest.raises(posekit.InvalidInputError, match="Expected quads of shape"):
        template.fit_templates(gray, [np.zeros((3, 2))], [cells], [8])
    with pytest.raises(posekit.InvalidInputError, match="Expected as many cells"):
        template.fit_templates(gray, quads, [cells], [8])
    with pytest.raises(posekit.InvalidInputError, match="Expected a grey image"):
        template.fit_templates(np.zeros((4, 4, 3), np.uint8), [], [], [])


@pytest.mark.parametrize("preset", ["distorted", "fisheye"])
def test_the_lens_is_undone_before_the_fit(preset: str) -> None:
    """The pixels are undistorted, and the blur (the image's, isotropic in distorted pixels)
    is carried through the undistortion's Jacobian: without that, fisheye corners were worse
    than the edge fit's."""
    detector = _detector(preset, 8, 11, refine="template")
    assert detector.camera is not None and detector.camera.has_distortion
    edges = _errors_by_tag(preset, 8, 11, _detector(preset, 8, 11).detect)
    whole = _errors_by_tag(preset, 8, 11, detector.detect)
    common = edges.keys() & whole.keys()
    assert common
    assert _median_on(whole, common) <= _median_on(edges, common)


def test_refine_modes_are_checked() -> None:
    assert posekit.Detector(refine=True).refine_mode == "edges"
    assert posekit.Detector(refine=False).refine_mode == "none"
    assert posekit.Detector(refine="template").refine
    with pytest.raises(posekit.InvalidInputError, match="Expected refine to be one of"):
        posekit.Detector(refine="fast")


def test_only_small_tags_are_fitted_whole() -> None:
    """Above ``TEMPLATE_MAX_CELL_PX`` the edge fit's corners stay as they are."""
    images, _ = _scenes("standard", 8, 11)
    edges = _detector("standard", 8, 11)
    whole = _detector("standard", 8, 11, refine="template")
    width = get_family("tag36h11").width_at_border
    changed = {True: 0, False: 0}
    for gray in images:
        for a, b in zip(edges.detect(gray), whole.detect(gray), strict=True):
            small = template.quad_cell_px(a.corners, width) < template.TEMPLATE_MAX_CELL_PX
            moved = bool(np.abs(a.corners - b.corners).max() > 0)
            assert moved or not small or not b.refined
            changed[small] += moved
    assert changed[False] == 0 and changed[True] >= 1


def _template_chi2(preset: str, count: int, seed: int) -> list[float]:
    """Chi-square per degree of freedom of the template-fitted tags' corners against the
    truth, under their reported covariance."""
    images, truths = _scenes(preset, count, seed)
    detector = _detector(preset, count, seed, refine="template")
    width = get_family("tag36h11").width_at_border
    out = []
    for gray, truth in zip(images, truths, strict=True):
        found, _ = match_detections(detector.detect(gray), truth)
        for m in found:
            d = m.detection
            if d is None or m.truth.visible_fraction < 1.0 or d.corner_covariance is None:
                continue
            if template.quad_cell_px(d.corners, width) < template.TEMPLATE_MAX_CELL_PX:
                e = (d.corners - m.truth.corners).reshape(8)
                out.append(float(e @ np.linalg.solve(d.corner_covariance, e)) / 8)
    return out


def test_the_covariance_counts_jpegs_correlated_residuals(monkeypatch: pytest.MonkeyPatch) -> None:
    """``small`` is JPEG at quality 80: neighbouring residuals correlate (about 0.2), and a
    covariance that counts the pixels as independent is 1.4x too small."""
    honest = _template_chi2("small", 12, 2)
    assert len(honest) >= 25
    assert 0.75 <= np.mean(honest) <= 1.3, np.mean(honest)
    monkeypatch.setattr(template, "_correlation_inflation", lambda *_: 1.0)
    assert np.mean(_template_chi2("small", 12, 2)) > 1.3


def test_every_tag_is_fitted_whole_at_an_infinite_cell_limit() -> None:
    """``template_max_cell_px=inf`` (``--template-cells inf``): large tags too, and their
    corners nearer the truth than the edge fit's (``standard``)."""
    small_only = _errors_by_tag(
        "standard", 6, 4, _detector("standard", 6, 4, refine="template").detect
    )
    every = _errors_by_tag(
        "standard",
        6,
        4,
        _detector("standard", 6, 4, refine="template", template_max_cell_px=math.inf).detect,
    )
    common = small_only.keys() & every.keys()
    changed = [k for k in common if small_only[k] != every[k]]
    assert len(changed) >= 5
    assert _median_on(every, set(changed)) < _median_on(small_only, set(changed))
    for bad in (0, -1.0, "six", math.nan):
        with pytest.raises(posekit.InvalidInputError, match="template_max_cell_px"):
            posekit.Detector(template_max_cell_px=bad)  # type: ignore[arg-type]


def test_a_sharpened_images_halos_are_in_its_printed_image(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """With a camera's sharpening (``EdgeFit.sharpening``, found by the edge fit) the
    printed image is fitted with its halos, ``(1 + a) T(s) - a T(sqrt(s^2 + 1))``. On 20
    `photo` scenes (the tags all three fits find) the whole-tag fit's corner median goes
    from 0.042 to 0.017 px with them; without, it was worse than the edge fit's own, 0.028
    px, once that fitted the halos."""
    edges = _errors_by_tag("photo", 20, 0, _detector("photo", 20, 0).detect)
    whole = _errors_by_tag("photo", 20, 0, _detector("photo", 20, 0, refine="template").detect)
    fit = template.fit_templates

    def unsharpened(*args: Any) -> Any:
        return fit(*args[:5])

    monkeypatch.setattr(sys.modules["posekit.detect"], "fit_templates", unsharpened)
    plain = _errors_by_tag("photo", 20, 0, _detector("photo", 20, 0, refine="template").detect)
    common = edges.keys() & whole.keys() & plain.keys()
    assert len(common) >= 40
    assert _median_on(whole, common) < 0.6 * _median_on(plain, common)
    assert _median_on(whole, common) <= _median_on(edges, common)


def test_the_sharpened_printed_images_derivatives_are_its_own() -> None:
    """``posekit.template._model``'s Jacobian with halos is its values' (central differences,
    to 2 % of each parameter's largest derivative, over the pixels under the image's
    limits), at the start, where the pixels' motion with the corners is exact."""
    images, _ = _scenes("photo", 4, 0)
    detector = _detector("photo", 4, 0, refine="none")
    for gray in images:
        dets = [d for d in detector.detect(gray) if printed_cells(d.family, d.id) is not None]
        if dets:
            break
    family = get_family(dets[0].family)
    px, used, ideal = template._gather(
        gray,
        [d.corners for d in dets],
        [_cells(d.family, d.id) for d in dets],
        [family.width_at_border] * len(dets),
        None,
    )
    assert px is not None
    params = np.zeros((len(used), template._N))
    params[:, :8] = ideal
    params[:, template._A], params[:, template._B] = 40.0, 160.0
    params[:, template._BX], params[:, template._GY] = 0.5, -0.3
    params[:, template._S] = 0.7
    _, J = template._evaluate(params, px, True, None, 1.3)
    assert J is not None
    # A pixel at the image's limit has a residual only while the model is inside it.
    measured = np.ones(len(J), dtype=bool)
    for part, chunk in px.chunks:
        if chunk.clipped is not None:
            measured[part] = chunk.clipped == 0
    for k in range(template._N):
        h = 1e-2 if k < 8 or k == template._S else 1e-1
        moved = []
        for sign in (1.0, -1.0):
            shifted = params.copy()
            shifted[:, k] += sign * h
            moved.append(template._evaluate(shifted, px, False, None, 1.3)[0])
        numeric = -(moved[0] - moved[1]) / (2.0 * h)
        scale = np.abs(numeric).max()
        assert np.abs(J[:, k] - numeric)[measured].max() <= 0.02 * scale, k
