"""`mbrig session check` and `session info` on rectified sets: made by the virtual-set writer
(session.json's rig is the string "synthetic", no journal), broken in the ways a copied or
imported set breaks (mbrig.formats.rectified_check)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from mbrig.formats.rectified import RectifiedSet
from mbrig.formats.rectified_check import check_rectified
from mbrig.tools.cli import main
from mbrig.train.virtual_sets import write_layered_set


@pytest.fixture()
def layered(tmp_path):
    return write_layered_set(tmp_path / "set", 3, size=(64, 32))


def test_a_whole_set_checks_ok_and_info_summarises_it(layered, capsys):
    report = check_rectified(RectifiedSet(layered))
    assert report.ok and (report.scenes, report.complete, report.with_depth, report.size) == (3, 3, 3, (64, 32))
    assert main(["session", "check", str(layered)]) == 0
    out = capsys.readouterr().out
    assert "3 of 3 scene(s) complete, 64x32 px, ground-truth depth in 3" in out and out.rstrip().endswith("OK")
    assert "journal lists nothing" not in out
    assert main(["session", "info", str(layered)]) == 0
    out = capsys.readouterr().out
    assert "rig         synthetic" in out and "baselines 2.000, 10.000 mm" in out and "rectified   3 of 3" in out


def test_each_broken_file_is_named(layered, capsys):
    r = layered / "rectified"
    (r / "0000" / "R2.png").write_bytes(b"not a png")
    (r / "0001" / "R1.png").unlink()
    cv2.imwrite(str(r / "0002" / "depth.png"), np.zeros((32, 64), np.uint16))  # no valid pixel
    report = check_rectified(RectifiedSet(layered))
    assert not report.ok and report.complete == 2
    assert sorted(p.split(": ", 1)[1] for p in report.problems) == [
        "ground truth has no valid (non-zero) pixel", "missing", "not a PNG file (bad header)"]
    assert all(p.startswith(str(r)) for p in report.problems)
    assert main(["session", "check", str(layered), "--json"]) == 1
    data = json.loads(capsys.readouterr().out)
    assert data["rectified_set"]["ok"] is False and len(data["rectified_set"]["problems"]) == 3


def test_a_scene_without_l_is_unfinished_not_broken(layered, capsys):
    """rectify writes L last: a scene without it is what an interrupted run leaves (exit 3)."""
    (layered / "rectified" / "0001" / "L.png").unlink()
    report = check_rectified(RectifiedSet(layered))
    assert report.problems == [] and report.unfinished == ["0001"] and report.exit_code == 3
    assert main(["session", "check", str(layered)]) == 3
    assert "INTERRUPTED: `mbrig rectify` finishes the unfinished scenes" in capsys.readouterr().out


def test_sizes_and_kinds_must_agree(layered):
    r = layered / "rectified"
    cv2.imwrite(str(r / "0001" / "R1.png"), np.zeros((16, 32, 3), np.uint8))
    cv2.imwrite(str(r / "0002" / "R1.png"), np.zeros((32, 64), np.uint8))  # grey, not colour
    cv2.imwrite(str(r / "0000" / "depth.png"), np.ones((32, 64), np.uint8))  # 8-bit ground truth
    problems = check_rectified(RectifiedSet(layered)).problems
    assert any("0001/R1.png: 32x16 px, expected 64x32" in p for p in problems)
    assert any("0002/R1.png: a view must be 8-bit colour" in p for p in problems)
    assert any("0000/depth.png: ground truth must be a 1-channel uint16 PNG" in p for p in problems)
    fast = check_rectified(RectifiedSet(layered), decode=False).problems  # headers only: the size still shows
    assert len(fast) == 1 and "32x16 px" in fast[0]


def test_an_empty_rectified_folder_is_unfinished(tmp_path, capsys):
    (tmp_path / "s" / "rectified").mkdir(parents=True)
    assert main(["session", "check", str(tmp_path / "s")]) == 3
    assert "run `mbrig rectify` first" in capsys.readouterr().out


def test_rectify_check_runs_on_a_set_without_raw_views(tmp_path, capsys):
    """A set made (or imported) already rectified has no raw views, no stage captures and a
    rig.json without the raw camera: its vertical-disparity check still runs on the scenes."""
    s = write_layered_set(tmp_path / "set", 2, size=(128, 64))
    assert main(["rectify", str(s), "--check"]) == 0
    out = capsys.readouterr().out
    assert "the set has no stage captures" in out and "scene 0000 features: dy RMS" in out
    assert json.loads((s / "rectified" / "check.json").read_text())["scene_views"]["scenes"].keys() == {"0000", "0001"}
