"""Intrinsics: accuracy on known cameras, outlier rejection, quality figures, report, rig files."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mbrig.calibrate.board_views import default_camera, project_board, random_board_poses, render_board
from mbrig.calibrate.detect import Detection
from mbrig.calibrate.errors import CalibrationError
from mbrig.calibrate.intrinsics import calibrate_detections, calibrate_intrinsics
from mbrig.calibrate.quality import assess, corner_coverage, cross_validate, intrinsics_covariance, ros_coverage
from mbrig.fileio import atomic_write_image
from mbrig.formats.board import BoardSpec

#: several seconds or more in all: left out of `make test-fast`
pytestmark = pytest.mark.slow

BOARD = BoardSpec()
CAM = default_camera((640, 480))


def _check_accuracy(result, cam):
    K, Kt = result.K, cam.K_array
    assert abs(K[0, 0] / Kt[0, 0] - 1) < 0.003, f"fx {K[0, 0]:.2f} vs {Kt[0, 0]:.2f}"
    assert abs(K[1, 1] / Kt[1, 1] - 1) < 0.003, f"fy {K[1, 1]:.2f} vs {Kt[1, 1]:.2f}"
    assert abs(K[0, 2] - Kt[0, 2]) < 1.5 and abs(K[1, 2] - Kt[1, 2]) < 1.5
    assert abs(result.dist[0] - cam.dist_array[0]) < 0.01


@pytest.fixture(scope="module")
def forty_views():
    """40 views of exact projections with 0.2 px Gaussian corner noise (the issue's setting)."""
    rng = np.random.default_rng(11)
    poses = random_board_poses(BOARD, CAM, 40, rng)
    return [project_board(BOARD, CAM, r, t, 0.2, rng, source=f"view{i:02d}") for i, (r, t) in enumerate(poses)]


@pytest.fixture(scope="module")
def result40(forty_views):
    return calibrate_detections(forty_views)


def test_forty_views_at_0p2px_noise_meet_the_targets(result40):
    _check_accuracy(result40, CAM)
    assert 0.2 < result40.rms_px < 0.35  # 0.2 px per axis -> ~0.28 px 2-D RMS
    assert result40.n_views == 40


@pytest.mark.timeout(120)
def test_rendered_views_detect_and_calibrate(tmp_path):
    """The full path: 40 rendered 640x480 images with sensor noise, detected and calibrated."""
    rng = np.random.default_rng(3)
    files = []
    for i, (r, t) in enumerate(random_board_poses(BOARD, CAM, 40, rng)):
        img = render_board(BOARD, CAM, r, t, supersample=1)
        img = np.clip(img + rng.normal(0, 2.0, img.shape), 0, 255).astype(np.uint8)
        files.append(tmp_path / f"{i:04d}.png")
        atomic_write_image(files[-1], img)
    result = calibrate_intrinsics(files, BOARD, workers=2)
    _check_accuracy(result, CAM)
    assert result.rms_px < 0.3
    assert result.image_size == (640, 480)


def test_own_covariance_matches_opencv_std(result40):
    cov, names = intrinsics_covariance(result40)
    ours = np.sqrt(np.diag(cov))
    theirs = result40.std_intrinsics[: len(names)]
    np.testing.assert_allclose(ours, theirs, rtol=0.05)
    # and the truth lies within 4 sigma for fx, fy, cx, cy
    err = np.array([result40.K[0, 0] - CAM.K_array[0, 0], result40.K[1, 1] - CAM.K_array[1, 1], result40.K[0, 2] - CAM.K_array[0, 2], result40.K[1, 2] - CAM.K_array[1, 2]])
    assert np.all(np.abs(err) < 4 * ours[:4])


def test_outlier_corners_and_views_are_dropped_with_reasons(forty_views):
    rng = np.random.default_rng(5)
    dets = list(forty_views[:20])
    d = dets[3]
    bad = d.corners_px.copy()
    bad[:3] += 6.0  # three mislocated corners
    dets[3] = Detection(d.source, d.image_size, d.ids, bad, d.object_m)
    d = dets[7]
    dets[7] = Detection(d.source, d.image_size, d.ids, d.corners_px + rng.normal(0, 3.0, d.corners_px.shape), d.object_m)
    result = calibrate_detections(dets)
    reasons = {x.source: x.reason for x in result.dropped}
    assert "view03" in reasons and "3 corner(s)" in reasons["view03"]
    assert "view07" in reasons and "median" in reasons["view07"]
    assert result.n_views == 19 and result.n_corners_rejected >= 3
    assert result.rms_px < 0.35
    plain = calibrate_detections(dets, reject=False)
    assert plain.rms_px > 2 * result.rms_px


def test_too_few_views_and_mixed_sizes(forty_views):
    with pytest.raises(CalibrationError, match="too few usable views: 3"):
        calibrate_detections(forty_views[:3])
    d = forty_views[0]
    odd = Detection("odd.png", (1280, 720), d.ids, d.corners_px, d.object_m)
    with pytest.raises(CalibrationError, match="mixed image sizes: odd.png is 1280x720"):
        calibrate_detections(list(forty_views[1:10]) + [odd])
    with pytest.raises(CalibrationError, match="unknown distortion model"):
        calibrate_detections(forty_views, model="fisheye")


def test_rational_model_runs(forty_views):
    result = calibrate_detections(forty_views[:20], model="rational")
    assert len(result.dist) >= 8
    assert abs(result.K[0, 0] / CAM.K_array[0, 0] - 1) < 0.01


def test_coverage_names_gaps_and_ros_figures(forty_views):
    left = []
    for d in forty_views:
        keep = d.corners_px[:, 0] < 300
        if keep.sum() >= 6:
            left.append(d.subset(keep))
    cov = corner_coverage(left, (640, 480))
    assert "no corners in the top-right quarter" in cov["gaps"] and "no corners in the bottom-right quarter" in cov["gaps"]
    assert "no corners near the right edge" in cov["gaps"]
    full = corner_coverage(forty_views, (640, 480))
    assert not [g for g in full["gaps"] if "quarter" in g]
    assert full["fraction"] > cov["fraction"]
    ros = ros_coverage(forty_views)
    assert set(ros) == {"x", "y", "size", "skew"} and all(0 <= v <= 1 for v in ros.values())
    assert ros_coverage(left)["x"] < ros["x"]


def test_cross_validation_difference_is_about_the_uncertainty(result40):
    cross = cross_validate(result40)
    assert cross is not None
    assert cross["diff_px"].shape == cross["expected_px"].shape == (24, 32)
    assert 0.2 < cross["ratio"] < 3.0, cross["ratio"]
    figures, verdicts = assess(result40, cross)
    names = [v.figure for v in verdicts]
    assert names[0] == "RMS reprojection" and "cross-validation" in names and "corner coverage" in names
    assert verdicts[0].level == "good"  # 0.28 px <= 0.3
    json.dumps(figures)  # JSON-ready


def test_rms_verdict_levels(forty_views):
    rng = np.random.default_rng(9)
    noisy = [Detection(d.source, d.image_size, d.ids, d.corners_px + rng.normal(0, 0.5, d.corners_px.shape), d.object_m) for d in forty_views[:15]]
    result = calibrate_detections(noisy, reject=False)
    _, verdicts = assess(result, None)
    assert verdicts[0].level == "warn" and "> 0.5" in verdicts[0].text
