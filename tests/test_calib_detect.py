"""ChArUco detection: real photos detect; bad images get one clear reason."""

from __future__ import annotations

import numpy as np
import pytest

from mbrig.calibrate.board_views import default_camera, noise_texture, project_board, random_board_poses, render_board
from mbrig.calibrate.detect import (
    Detection,
    DetectionFailure,
    ImageReadError,
    detect_board,
    detect_images,
    expand_images,
    is_non_collinear,
    read_gray,
)
from mbrig.calibrate.errors import CalibrationError
from mbrig.formats.board import BoardSpec, load_board_spec, save_board_spec
from mbrig.formats.errors import BoardSpecError

REAL = "charuco-photos-pycamset-cam3"
REAL_BOARD = BoardSpec(20, 20, 4.0, 3.2, "DICT_4X4_1000", legacy=False)


@pytest.fixture(scope="module")
def real_photos(test_data):
    files = sorted((test_data / REAL).glob("*.jpg"))
    assert len(files) == 3
    return files


def test_real_photos_detect(real_photos):
    results = detect_images(real_photos, REAL_BOARD, workers=2)
    for r in results:
        assert isinstance(r, Detection), getattr(r, "reason", r)
        assert 70 <= r.n_corners <= 130
        assert r.image_size == (1280, 1024)
        assert r.corners_px.shape == (r.n_corners, 2) and r.object_m.shape == (r.n_corners, 3)
        # board coordinates are the corners' ids on the 4 mm grid
        grid = BoardSpec.chessboard_corners_m(REAL_BOARD)[r.ids]
        np.testing.assert_allclose(grid, r.object_m, atol=1e-9)


def test_wrong_legacy_flag_is_named(real_photos):
    legacy = BoardSpec(20, 20, 4.0, 3.2, "DICT_4X4_1000", legacy=True)
    r = detect_board(read_gray(real_photos[0]), legacy, source=str(real_photos[0]))
    assert isinstance(r, DetectionFailure)
    assert "legacy" in r.reason and "legacy = false" in r.reason


def test_wrong_square_count_is_named_not_the_legacy_flag(real_photos):
    # 21x21 has an odd number of rows: the legacy flag changes nothing, the counts are wrong
    wrong = BoardSpec(21, 21, 4.0, 3.2, "DICT_4X4_1000", legacy=False)
    r = detect_board(read_gray(real_photos[0]), wrong, source=str(real_photos[0]))
    assert isinstance(r, DetectionFailure)
    assert "21x21" in r.reason and "legacy" not in r.reason


def test_wrong_dictionary_and_boardless_and_blurry(real_photos):
    wrong = BoardSpec(20, 20, 4.0, 3.2, "DICT_6X6_1000")
    r = detect_board(read_gray(real_photos[0]), wrong)
    assert isinstance(r, DetectionFailure) and "dictionary" in r.reason
    rng = np.random.default_rng(0)
    r = detect_board(noise_texture(rng, (320, 240)), REAL_BOARD)
    assert isinstance(r, DetectionFailure) and "no board markers" in r.reason
    import cv2

    board = BoardSpec()
    cam = default_camera((640, 480))
    (rv, tv), = random_board_poses(board, cam, 1, rng)
    img = render_board(board, cam, rv, tv)
    assert isinstance(detect_board(img, board), Detection)
    blurry = cv2.GaussianBlur(img, (0, 0), 8)
    r = detect_board(blurry, board)
    assert isinstance(r, DetectionFailure) and "blurry" in r.reason


def test_corrupt_and_missing_images(tmp_path):
    bad = tmp_path / "0001.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    empty = tmp_path / "0002.png"
    empty.write_bytes(b"")
    with pytest.raises(ImageReadError, match="0001.png: not a readable image"):
        read_gray(bad)
    with pytest.raises(ImageReadError, match="empty"):
        read_gray(empty)
    results = detect_images([bad, empty, tmp_path / "nope.png"], BoardSpec(), workers=1)
    assert all(isinstance(r, DetectionFailure) for r in results)
    assert "corrupt" in results[0].reason and "empty" in results[1].reason and "cannot read" in results[2].reason


def test_expand_images(tmp_path):
    with pytest.raises(CalibrationError, match="matches no images"):
        expand_images(str(tmp_path / "*.png"))
    (tmp_path / "calib" / "intrinsics").mkdir(parents=True)
    with pytest.raises(CalibrationError, match="no images"):
        expand_images(tmp_path)
    for n in ("0001.png", "0000.png", "notes.txt"):
        (tmp_path / "calib" / "intrinsics" / n).write_bytes(b"x")
    assert [p.name for p in expand_images(tmp_path)] == ["0000.png", "0001.png"]
    assert [p.name for p in expand_images(str(tmp_path / "calib" / "intrinsics" / "*.png"))] == ["0000.png", "0001.png"]


def test_collinear_and_too_few_corners():
    board = BoardSpec()
    line = np.array([[0, 0, 0], [0.02, 0, 0], [0.04, 0, 0], [0.06, 0, 0]], float)
    assert not is_non_collinear(line)
    assert is_non_collinear(board.chessboard_corners_m())
    cam = default_camera((320, 240))
    (rv, tv), = random_board_poses(board, cam, 1, np.random.default_rng(1))
    det = project_board(board, cam, rv, tv)
    assert det.n_corners > 6


def test_board_spec_round_trip_and_errors(tmp_path):
    spec = BoardSpec(9, 6, 25.0, 18.0, "DICT_4X4_250", legacy=True)
    for name in ("b.toml", "b.json"):
        save_board_spec(spec, tmp_path / name)
        assert load_board_spec(tmp_path / name) == spec
    (tmp_path / "bad.toml").write_text("squares_x = 9\nsquare_size = 3\n")
    with pytest.raises(BoardSpecError, match="bad.toml: unknown field"):
        load_board_spec(tmp_path / "bad.toml")


def test_real_photos_too_few_for_a_calibration_and_cli_detect(real_photos, tmp_path, capsys):
    from mbrig.calibrate.intrinsics import calibrate_intrinsics
    from mbrig.tools.cli import main

    with pytest.raises(CalibrationError, match=r"too few usable views: 3 of 3 images \(need >= 5\)"):
        calibrate_intrinsics(real_photos, REAL_BOARD, workers=1)
    save_board_spec(REAL_BOARD, tmp_path / "board.toml")
    assert main(["board", "detect", "--spec", str(tmp_path / "board.toml"), *map(str, real_photos)]) == 0
    out = capsys.readouterr().out
    assert "board found in 3 of 3 images" in out and "corners" in out


def test_printed_board_png_is_at_true_scale_and_detects(tmp_path):
    """`mbrig board make --out X.png --dpi D`: the board detects in its own page and one board mm is
    D / 25.4 px (what a printer at 100 % needs)."""
    from mbrig.tools.cli import main

    spec = BoardSpec()
    save_board_spec(spec, tmp_path / "board.toml")
    dpi = 120
    assert main(["board", "make", "--spec", str(tmp_path / "board.toml"), "--out", str(tmp_path / "b.png"), "--dpi", str(dpi)]) == 0
    det = detect_board(read_gray(tmp_path / "b.png"), spec)
    assert isinstance(det, Detection) and det.n_corners == (spec.squares_x - 1) * (spec.squares_y - 1)
    # affine fit board mm -> page px: both axes at dpi / 25.4 px per mm, no shear
    A = np.c_[det.object_m[:, :2] * 1000.0, np.ones(len(det.ids))]
    sol, *_ = np.linalg.lstsq(A, det.corners_px, rcond=None)
    px_per_mm = dpi / 25.4
    assert np.allclose(np.linalg.norm(sol[:2], axis=1), px_per_mm, rtol=0.005), sol
    assert abs(float(sol[0] @ sol[1])) < 1e-3 * px_per_mm**2
