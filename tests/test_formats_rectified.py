"""The rectified set (mbrig.formats.rectified): its depth codec, reader and writers."""

from __future__ import annotations

import cv2
import numpy as np

from mbrig.formats.rectified import (
    DEPTH_FILE,
    DEPTH_MM_MAX,
    RECTIFIED_DIR,
    STAMP_FILE,
    RectifiedSet,
    decode_depth_mm,
    encode_depth_mm,
)
from mbrig.formats.session import SessionFolder


def test_depth_codec_round_trip_to_the_millimetre():
    d = np.array([[0.001, 0.5, 1.2344], [12.3456, 65.535, 3.0]], dtype=np.float32)
    mm = encode_depth_mm(d)
    assert mm.dtype == np.uint16 and mm.tolist() == [[1, 500, 1234], [12346, 65535, 3000]]
    back = decode_depth_mm(mm)
    assert back.dtype == np.float32
    assert np.all(np.abs(back - d) <= 0.0005 + 1e-6)
    assert np.array_equal(encode_depth_mm(back), mm)  # decoding then encoding is exact


def test_depth_codec_zero_means_invalid():
    d = np.array([0.0, -1.0, np.nan, np.inf, -np.inf, 0.0004])
    assert encode_depth_mm(d).tolist() == [0, 0, 0, 0, 0, 0]
    assert decode_depth_mm(np.array([0, 1000], np.uint16)).tolist() == [0.0, 1.0]


def test_depth_codec_beyond_the_format_is_invalid_or_clipped():
    d = np.array([65.5354, 65.5356, 70.0, 1e9, 0.0004, np.inf])
    assert encode_depth_mm(d).tolist() == [65535, 0, 0, 0, 0, 0]
    # saturate: every finite positive depth stays valid, clipped into [1, 65535] mm
    assert encode_depth_mm(d, saturate=True).tolist() == [65535, 65535, 65535, 65535, 1, 0]
    assert DEPTH_MM_MAX == 65535


def test_writers_and_reader(tmp_path):
    rect = RectifiedSet(tmp_path / "S")
    assert rect.path == SessionFolder(tmp_path / "S").rectified_dir == tmp_path / "S" / RECTIFIED_DIR
    assert not rect.exists() and rect.scenes() == [] and rect.read_stamp() is None
    img = {v: np.full((8, 12, 3), 40 * (i + 1), np.uint8) for i, v in enumerate(("L", "R1", "R2"))}
    depth = encode_depth_mm(np.full((8, 12), 1.5))
    rect.write_scene(0, img, depth)
    (rect.path / ".0001.tmp").mkdir()  # left by an interrupted maker: written anew
    rect.write_scene_whole(1, img)
    (rect.path / ".0002.tmp").mkdir()  # a scene being written is not listed
    rect.write_scene(3, {"R1": img["R1"], "R2": img["R2"]})  # interrupted before L.png
    rect.write_stamp({"rig_sha256": "ab", "rect_size": [12, 8], "mirrored": False})

    assert rect.scene_names() == ["0000", "0001", "0003"] == rect.scene_names(digits_only=True)
    scenes = rect.scenes()
    assert [s.name for s in scenes] == ["0000", "0001", "0003"]
    assert scenes[0].depth == rect.depth_path(0) == rect.path / "0000" / DEPTH_FILE
    assert scenes[1].depth is None and scenes[0].missing == [] and scenes[2].missing == ["L"]
    assert scenes[0].views["R2"] == rect.view_path("0000", "R2")
    got = cv2.imread(str(rect.depth_path(0)), cv2.IMREAD_UNCHANGED)
    assert got.dtype == np.uint16 and np.all(got == 1500)
    assert np.array_equal(cv2.imread(str(rect.view_path(1, "R1"))), img["R1"])
    assert rect.scene_files(0, depth=True) == [rect.view_path(0, v) for v in ("L", "R1", "R2")] + [rect.depth_path(0)]
    assert rect.stamp_path.name == STAMP_FILE and rect.read_stamp() == {"rig_sha256": "ab", "rect_size": [12, 8], "mirrored": False}
    rect.stamp_path.write_text("{torn")
    assert rect.read_stamp() is None  # an unreadable stamp counts as none: everything is redone


def test_session_folder_plan_positions(tmp_path):
    folder = SessionFolder(tmp_path / "S")
    folder.write_session_info({"rig": "x", **folder.positions_entry((0, 2, 10.5))})
    assert folder.session_info == {"rig": "x", "positions_mm": [0.0, 2.0, 10.5]}
    assert folder.positions_mm == (0.0, 2.0, 10.5)
    assert folder.plan_positions({"plan": {"positions_mm": [0, 3, 9]}}) == (0.0, 3.0, 9.0)
    assert folder.plan_positions({}) is None and folder.plan_positions({"positions_mm": ["a"]}) is None
    assert folder.rig_path == tmp_path / "S" / "rig.json"
    assert SessionFolder.meta_path(tmp_path) == tmp_path / "meta.json"
    assert not folder.is_journaled()
    folder.append_journal({"kind": "scene", "id": 0, "files": []})
    assert folder.is_journaled()
