"""One pose-coverage definition (ROS style, from the detected corners) for the capture and the report.

``mbrig capture intrinsics`` (capture/calib_capture.py) and ``mbrig calibrate intrinsics``
(calibrate/quality.py) must report the same x / y / size / skew coverage for the same views;
the figures are checked against hand-computed values and a brute-force rectangle search.
"""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pytest

from mbrig.calibrate.board_views import default_camera, project_board, random_board_poses
from mbrig.calibrate.coverage import COVERAGE_DEFINITION, board_rectangle, coverage_progress, view_coverage
from mbrig.calibrate.quality import assess, ros_coverage
from mbrig.capture.calib_capture import Coverage, board_sample
from mbrig.formats.board import BoardSpec
from mbrig.formats.rigfile import Rig

BOARD = BoardSpec()
SIZE = (640, 480)
PINHOLE = Rig.from_camera(np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]]), np.zeros(5), SIZE)


def _views(n: int = 12, seed: int = 3) -> list:
    cam = default_camera(SIZE)
    rng = np.random.default_rng(seed)
    out = []
    for k, (r, t) in enumerate(random_board_poses(BOARD, cam, n, rng, fill=0.8)):
        d = project_board(BOARD, cam, r, t, noise_px=0.1, rng=rng, source=f"v{k}")
        if k % 3 == 0:  # a board partly out of view: only the corners left of the centre line seen
            d = d.subset(d.corners_px[:, 0] < SIZE[0] / 2)
        if d.n_corners >= 6:
            out.append(d)
    return out


def _fronto(z_m: float = 0.5, shift_m: tuple[float, float] = (0.0, 0.0)):
    """A fronto-parallel board centred on the optical axis (plus shift) of the pinhole camera."""
    bw, bh = BOARD.size_m
    t = np.array([-bw / 2 + shift_m[0], -bh / 2 + shift_m[1], z_m])
    return project_board(BOARD, PINHOLE, np.zeros(3), t)


def test_capture_and_report_agree_on_the_same_views():
    views = _views()
    assert any(d.n_corners < 40 for d in views)  # partial views are where outline and corners differ
    cov = Coverage()
    for d in views:
        cov.samples.append(board_sample(d.corners_px, d.object_m, d.image_size, BOARD))
    report = ros_coverage(views)
    assert cov.progress() == pytest.approx(report, abs=1e-12)
    assert set(report) == {"x", "y", "size", "skew"} and 0 < report["size"] <= 1


def test_fronto_parallel_board_figures_by_hand():
    d = _fronto()
    s = view_coverage(d.corners_px, d.object_m, d.image_size)
    f, z, sq = 600.0, 0.5, BOARD.square_m
    side_x = (BOARD.squares_x - 2) * sq * f / z  # inner-corner extent, px
    side_y = (BOARD.squares_y - 2) * sq * f / z
    area = side_x * side_y
    assert s["size"] == pytest.approx(math.sqrt(area / (640 * 480)), rel=1e-6)
    assert s["skew"] == pytest.approx(0.0, abs=1e-6)
    border = math.sqrt(area)
    assert s["x"] == pytest.approx((319.5 - border / 2) / (640 - border), abs=1e-6)
    assert s["y"] == pytest.approx((239.5 - border / 2) / (480 - border), abs=1e-6)


def test_a_cut_off_board_is_measured_by_what_was_detected():
    d = _fronto()
    left = d.subset(d.corners_px[:, 0] < 320)
    full = view_coverage(d.corners_px, d.object_m, d.image_size)
    part = view_coverage(left.corners_px, left.object_m, left.image_size)
    assert part["size"] < 0.8 * full["size"]  # only the seen half counts
    assert np.mean(left.corners_px[:, 0]) < 320 and part["x"] < full["x"] - 0.05


def test_skew_grows_with_the_tilt():
    import cv2

    bw, bh = BOARD.size_m
    skews = []
    for deg in (0, 20, 40):
        R = cv2.Rodrigues(np.array([np.deg2rad(deg), np.deg2rad(deg), 0.0]))[0]
        t = np.array([0, 0, 0.6]) - R @ np.array([bw / 2, bh / 2, 0])
        d = project_board(BOARD, PINHOLE, cv2.Rodrigues(R)[0].ravel(), t)
        skews.append(view_coverage(d.corners_px, d.object_m, d.image_size)["skew"])
    assert skews[0] < 1e-6 < skews[1] < skews[2]


def test_largest_rectangle_matches_brute_force():
    rng = np.random.default_rng(5)
    d = _fronto()
    for trial in range(5):
        keep = rng.random(d.n_corners) > 0.35
        sub = d.subset(keep)
        quad = board_rectangle(sub.corners_px, sub.object_m)
        keys = {tuple(np.round(p[:2] * 1e6).astype(int)) for p in sub.object_m}
        xs = sorted({k[0] for k in keys})
        ys = sorted({k[1] for k in keys})
        best = 0
        for x0, x1 in itertools.combinations(xs, 2):
            for y0, y1 in itertools.combinations(ys, 2):
                if {(x0, y0), (x1, y0), (x0, y1), (x1, y1)} <= keys:
                    best = max(best, (x1 - x0) * (y1 - y0))
        assert quad is not None and best > 0
        # the quad's corners are detected corners, and it spans the largest rectangle
        idx = [int(np.argmin(np.linalg.norm(sub.corners_px - q, axis=1))) for q in quad]
        assert all(np.allclose(sub.corners_px[i], q) for i, q in zip(idx, quad))
        obj = np.round(sub.object_m[idx, :2] * 1e6).astype(int)
        area = (obj[:, 0].max() - obj[:, 0].min()) * (obj[:, 1].max() - obj[:, 1].min())
        assert area == best, trial


def test_progress_counts_size_and_skew_from_zero():
    one = [{"x": 0.4, "y": 0.6, "size": 0.2, "skew": 0.25}]
    assert coverage_progress(one) == {"x": 0.0, "y": 0.0, "size": pytest.approx(0.5), "skew": pytest.approx(0.5)}
    two = one + [{"x": 0.9, "y": 0.1, "size": 0.1, "skew": 0.0}]
    p = coverage_progress(two)
    assert p["x"] == pytest.approx(0.5 / 0.7) and p["y"] == pytest.approx(0.5 / 0.7)
    assert p["size"] == pytest.approx(0.5) and p["skew"] == pytest.approx(0.5)
    assert coverage_progress([]) == {"x": 0.0, "y": 0.0, "size": 0.0, "skew": 0.0}


def test_report_verdict_uses_the_shared_figures():
    from mbrig.calibrate.intrinsics import calibrate_detections

    views = _views(14, seed=8)
    result = calibrate_detections(views, reject=False)
    figures, verdicts = assess(result)
    assert figures["ros_coverage"] == pytest.approx(ros_coverage(result.detections))
    line = next(v.line() for v in verdicts if v.figure == "pose coverage")
    assert f"size {figures['ros_coverage']['size']:.2f}" in line


@pytest.mark.timeout(60)
def test_resume_recomputes_samples_of_an_older_definition(tmp_path):
    """Frames kept by an older mbrig (outline-based samples, no definition tag) are re-measured."""
    from mbrig.calibrate.board_views import render_board
    from mbrig.calibrate.detect import Detection, detect_board
    from mbrig.capture.calib_capture import IntrinsicsCapture, KeepRule
    from mbrig.fileio import atomic_write_image, atomic_write_json
    from mbrig.formats.session import SessionFolder

    folder = SessionFolder(tmp_path / "S")
    cam = default_camera(SIZE)
    r, t = random_board_poses(BOARD, cam, 1, np.random.default_rng(2), fill=0.7)[0]
    image = render_board(BOARD, cam, r, t)
    det = detect_board(image, BOARD)
    assert isinstance(det, Detection)
    png = folder.intrinsics_image(0)
    atomic_write_image(png, image)
    atomic_write_json(png.with_suffix(".json"), {"kind": "intrinsics", "id": 0, "file": png.name,
                                                 "sample": {"x": 0.0, "y": 0.0, "size": 1.0, "skew": 1.0}})
    cap = IntrinsicsCapture(camera=None, folder=folder, board=BOARD, keep=KeepRule(count=1))  # type: ignore[arg-type]
    got = cap._kept_sample(0, detect_board)
    assert got == pytest.approx(view_coverage(det.corners_px, det.object_m, det.image_size))
    meta = json.loads(png.with_suffix(".json").read_text())
    meta["coverage_definition"] = COVERAGE_DEFINITION
    atomic_write_json(png.with_suffix(".json"), meta)
    assert cap._kept_sample(0, detect_board) == {"x": 0.0, "y": 0.0, "size": 1.0, "skew": 1.0}  # current tag: trusted
