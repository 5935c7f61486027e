"""The one rig.json reader's migration of files without "format", the one image-size type, and
the one camera-and-rig geometry (depth <-> disparity, at_width, head ranges)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from mbrig.formats.errors import RigFileError
from mbrig.formats.rigfile import RIG_FILE, load_rig, migrate_rig_dict, rig_from_dict, save_rig
from mbrig.imagesize import ImageSize, parse_image_size
from mbrig.train.geometry import MAX_DEPTH_M, RigGeometry, parse_rig

CALIBRATED = Path(__file__).parent / "data" / "calibrated-rig"


def test_rig_json_without_format_loads(tmp_path):
    """The calibrated rig.json with "format" removed (a pre-format file) loads to the same rig."""
    raw = json.loads((CALIBRATED / RIG_FILE).read_text())
    current = load_rig(CALIBRATED / RIG_FILE)
    old = {k: v for k, v in raw.items() if k != "format"}
    (tmp_path / RIG_FILE).write_text(json.dumps(old))
    migrated = load_rig(tmp_path / RIG_FILE)
    assert migrated.version == 0 and current.version == 1
    assert migrated.with_(version=1) == current
    assert parse_rig(old) == parse_rig(raw)
    # written back, it is the current format
    save_rig(migrated, tmp_path / "again.json")
    assert json.loads((tmp_path / "again.json").read_text())["format"] == "mbrig-rig"
    assert load_rig(tmp_path / "again.json") == current


def test_training_set_rig_json_of_the_previous_main_loads(tmp_path):
    """What train/virtual_sets wrote before it wrote through save_rig: no "format", no raw camera."""
    K = [[128.0, 0, 64], [0, 128.0, 32], [0, 0, 1]]
    old = {"version": 1, "synthetic": True, "note": "written by mbrig.train.virtual_sets (layered planes)",
           "baselines_mm": [2.0, 10.0], "K_rect": K, "rect_size": [128, 64], "size": [128, 64], "mirrored": False}
    (tmp_path / RIG_FILE).write_text(json.dumps(old))
    rig = load_rig(tmp_path / RIG_FILE, require_camera=False)
    assert rig.version == 0 and rig.K_rect == K and rig.rect_size == (128, 64) and rig.baselines_mm == [2.0, 10.0]
    with pytest.raises(RigFileError, match="not an mbrig rig file"):
        load_rig(tmp_path / RIG_FILE)  # calibration needs the raw camera
    info = parse_rig(old)
    assert info.baselines_mm == (2.0, 10.0) and info.focal_px == 128.0 and info.rect_size == (128, 64)
    # spellings: one migration function
    m = migrate_rig_dict({"P_rect": [r + [0.0] for r in K], "size_rect": [128, 64], "baselines_mm": {"small": 2, "wide": 10},
                          "R_views": [np.eye(3).tolist()]})
    assert m["K_rect"] == K and m["rect_size"] == [128, 64] and m["baselines_mm"] == [2, 10] and m["view_rotations"]
    with pytest.raises(RigFileError, match="version 9"):
        rig_from_dict({"format": "mbrig-rig", "version": 9})


def test_image_size_parser_and_divisibility():
    assert ImageSize.parse("256x512") == (256, 512) == parse_image_size("256X512")
    s = ImageSize.parse("128x256")
    assert (s.height, s.width, s.wh, str(s)) == (128, 256, (256, 128), "128x256")
    assert ImageSize.from_wh([640, 480]) == ImageSize(480, 640)
    for bad in ("256", "axb", "0x512", "-32x64", "32x64x3", ""):
        with pytest.raises(ValueError, match="HxW"):
            ImageSize.parse(bad)
    assert s.divisible_by(32) and s.divisible_by(128) and ImageSize(96, 256).divisible_by(64) is False
    assert ImageSize(100, 100).divisible_by(32) is False
    assert ImageSize(100, 300).rounded_to(32) == (96, 288) and ImageSize(10, 10).rounded_to(32) == (32, 32)


def test_geometry_round_trip_at_width_and_head_ranges():
    g = RigGeometry(606.0, 640, (2.0, 10.0), "test")
    depth = np.array([[0.2, 0.5], [1.0, 3.0]])
    for pair in ("small", "wide"):
        disp = g.disparity(depth, pair)
        assert disp[0, 0] == pytest.approx(606.0 * g.baseline_mm(pair) / 1000 / (0.2 * 640))
        np.testing.assert_allclose(g.depth(disp, pair), depth, rtol=1e-6)
    assert g.depth(np.array([0.0, -1.0, np.nan, 1e-12]), "wide").tolist() == [MAX_DEPTH_M] * 4  # the one clamping rule
    half = g.at_width(320)
    assert half.fx_px == 303.0 and half.width_px == 320 and half.baselines_mm == g.baselines_mm and g.at_width(640) is g
    disp = g.disparity(depth, "wide")
    np.testing.assert_array_equal(half.depth(disp, "wide"), g.depth(disp, "wide"))  # a fraction of width: resolution free
    small, wide = g.head_ranges(0.3)
    assert small == pytest.approx(2 * 606 / 640 * 2.0 / 1000 / 0.3) and wide == pytest.approx(2 * 606 / 640 * 10.0 / 1000 / 0.3)
    capped = g.head_ranges(1e-4)  # past both official caps: scaled down together, the ratio kept
    assert capped == pytest.approx((0.06, 0.3)) and capped[1] / capped[0] == pytest.approx(5.0)
    street = RigGeometry(221.7, 256, (100.0, 540.0), "street").head_ranges(1.6)  # only the wide one passes its cap
    assert street[1] == pytest.approx(0.3) and street[1] / street[0] == pytest.approx(5.4)
    # the one conversion caps the depth of a disparity too small (or <= 0) at max_depth_m
    from mbrig.train.geometry import depth_from_disparity

    d = np.array([0.0, 1e-9, 0.01, 0.2])
    cap = 606.0 * 0.01 / (1e-6 * 640)
    expect = np.minimum(606.0 * 0.01 / (np.maximum(d, 1e-30) * 640), cap)
    np.testing.assert_array_equal(depth_from_disparity(d, fx_px=606.0, width_px=640, baseline_m=0.01, max_depth_m=cap),
                                  expect)
