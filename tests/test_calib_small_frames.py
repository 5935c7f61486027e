"""Frames too small for the board: the user gets one line saying what size works.

On the virtual rig at 320x240 the default 11x8 board's markers are about 10 px across and are not
detected; the capture used to end with "show the whole board, closer ...", which no one can act on
on the virtual rig. Now every layer says what works: the frame size, or a board with larger squares.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mbrig.calibrate.detect import Detection, DetectionFailure, board_size_hint, detect_board, min_marker_px
from mbrig.calibrate.errors import CalibrationError
from mbrig.calibrate.intrinsics import calibrate_intrinsics
from mbrig.capture.calib_capture import IntrinsicsCapture, KeepRule
from mbrig.capture.camera import CameraSettings
from mbrig.capture.errors import CaptureError
from mbrig.fileio import atomic_write_image
from mbrig.formats.board import DEFAULT_BOARD, BoardSpec
from mbrig.formats.session import SessionFolder
from mbrig.sim.scene import presets, render
from mbrig.sim.virtual_camera import VirtualCamera


def _lens_at(lens, w: int, h: int):
    """The lens as the virtual camera delivers it at w x h (scaled by height, centre-cropped)."""
    k = h / lens.height
    crop = (lens.width * k - w) / 2
    return dataclasses.replace(lens, width=w, height=h, fx=lens.fx * k, fy=lens.fy * k,
                               cx=(lens.cx + 0.5) * k - 0.5 - crop, cy=(lens.cy + 0.5) * k - 0.5)


def _frame(seed: int, w: int, h: int) -> np.ndarray:
    base = presets.make_scene("charuco", seed=seed, board=DEFAULT_BOARD)
    scene = dataclasses.replace(base, camera=_lens_at(base.camera, w, h))
    img = render.render(scene, 0.0, rng=np.random.default_rng(seed), look=render.FrameLook(jpeg_quality=92)).image
    return np.ascontiguousarray(img[:, :, ::-1])


def test_the_hint_names_a_size_that_fits():
    assert min_marker_px(DEFAULT_BOARD) == pytest.approx(18.2)
    hint = board_size_hint(DEFAULT_BOARD, (320, 240))
    assert hint is not None and "320x240" in hint and "--width 640 --height 480" in hint and "6x4 squares" in hint
    assert "\n" not in hint
    assert board_size_hint(DEFAULT_BOARD, (640, 480)) is None and board_size_hint(DEFAULT_BOARD, (1280, 720)) is None
    big = BoardSpec(6, 4, 36.7, 27.5)  # the suggested board fits the small frame
    assert board_size_hint(big, (320, 240)) is None


def test_small_markers_are_named_not_blamed_on_the_legacy_flag():
    # virtual rig, 640x360, scene 902: 8 markers of about 13 px are decoded, no ChArUco corner
    det = detect_board(_frame(902, 640, 360), DEFAULT_BOARD, min_corners=12)
    assert isinstance(det, DetectionFailure)
    assert det.marker_px is not None and det.marker_px < min_marker_px(DEFAULT_BOARD)
    assert "px across" in det.reason and "legacy" not in det.reason


@pytest.mark.timeout(60)
def test_capture_at_320x240_ends_with_what_works(tmp_path):
    folder = SessionFolder(tmp_path / "S")
    scene = presets.make_scene("charuco", seed=3, board=DEFAULT_BOARD)
    said: list[str] = []
    with VirtualCamera(scene, buffer_size=0) as cam:
        cam.configure(CameraSettings(width=320, height=240, fourcc="MJPG"))
        cap = IntrinsicsCapture(cam, folder, DEFAULT_BOARD, KeepRule(count=2, max_tries=4), on_frame=lambda t, _: said.append(t),
                                before_frame=lambda i: cam.set_scene(presets.make_scene("charuco", seed=40 + i, board=DEFAULT_BOARD)))
        with pytest.raises(CaptureError) as e:
            cap.run()
    text = str(e.value)
    assert text.startswith("looked at 4 frames and kept 0 of 2: ") and "--width 640 --height 480" in text
    assert "show the whole board" not in text and "\n" not in text
    assert said[0].startswith("warning: ") and sum(t.startswith("warning") for t in said) == 1  # said once, up front


def test_calibrating_small_images_says_what_works(tmp_path):
    paths = []
    for s in range(3):
        p = tmp_path / f"{s}.png"
        atomic_write_image(p, _frame(910 + s, 320, 240))
        paths.append(p)
    with pytest.raises(CalibrationError) as e:
        calibrate_intrinsics(paths, DEFAULT_BOARD, workers=1)
    assert "found in none of the 3 images" in str(e.value) and "--width 640 --height 480" in str(e.value)


def test_the_suggested_size_works_on_the_virtual_rig():
    found = [isinstance(detect_board(_frame(920 + s, 640, 480), DEFAULT_BOARD, min_corners=12), Detection) for s in range(6)]
    assert sum(found) >= 4, found
