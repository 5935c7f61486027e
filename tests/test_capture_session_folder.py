"""The capture plan and the session folder (journal, readers, recovery, check) on real files."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from mbrig.capture.errors import CaptureError
from mbrig.formats.errors import SessionFormatError
from mbrig.capture.plan import CapturePlan, parse_positions
from mbrig.formats.session import SessionFolder
from mbrig.fileio import atomic_write_image, atomic_write_json, atomic_write_npy, sha256_file


def test_parse_positions():
    assert parse_positions("0,2,10") == (0.0, 2.0, 10.0)
    assert parse_positions("0:10:1") == tuple(float(i) for i in range(11))
    assert parse_positions("0:1:0.25") == (0.0, 0.25, 0.5, 0.75, 1.0)
    for bad in ("", "a,b", "0:10", "10:0:1", "0:10:0"):
        with pytest.raises(CaptureError, match="^positions ") as exc:
            parse_positions(bad)
        assert exc.value.field == "positions"


def test_plan_checks_and_serpentine_order():
    with pytest.raises(CaptureError, match="repeated"):
        CapturePlan(positions_mm=(0, 2, 2))
    with pytest.raises(CaptureError, match="^average_frames must be >= 1, got 0"):
        CapturePlan(average_frames=0)
    with pytest.raises(CaptureError, match="^settle_ms must be >= 0, got -100"):
        CapturePlan(settle_s=-0.1)
    plan = CapturePlan(positions_mm=(0.0, 2.0, 10.0), serpentine=True)
    fwd = plan.views(3, from_position_mm=0.0)
    back = plan.views(4, from_position_mm=10.0)
    assert [e.position_mm for e in fwd] == [0, 2, 10] and [e.view for e in fwd] == [0, 1, 2]
    assert [e.position_mm for e in back] == [10, 2, 0] and [e.view for e in back] == [2, 1, 0]
    assert [e.image_name for e in back] == ["pos2.png", "pos1.png", "pos0.png"]
    straight = CapturePlan().views(0, from_position_mm=10.0)
    assert [e.position_mm for e in straight] == [0, 2, 10]
    assert CapturePlan().flush_count(4) == 6 and CapturePlan(flush_frames=0).flush_count(4) == 0


def _fake_capture(folder: SessionFolder, scene: int, journal: bool = True, size=(32, 24)) -> list[dict]:
    """Write a scene the way the engine does (files, meta, then the journal line)."""
    d = folder.scene_dir(scene)
    files = []
    for k in range(3):
        img = np.full((size[1], size[0], 3), 10 * scene + k, np.uint8)
        sha = atomic_write_image(d / f"pos{k}.png", img)
        files.append({"path": f"scenes/{d.name}/pos{k}.png", "sha256": sha, "width": size[0], "height": size[1]})
        atomic_write_npy(d / f"depth{k}.npy", np.ones((size[1], size[0]), np.float32))
        files.append({"path": f"scenes/{d.name}/depth{k}.npy", "sha256": sha256_file(d / f"depth{k}.npy"),
                      "shape": [size[1], size[0]]})
    atomic_write_json(d / "meta.json", {"id": scene})
    files.append({"path": f"scenes/{d.name}/meta.json", "sha256": sha256_file(d / "meta.json")})
    if journal:
        folder.append_journal({"kind": "scene", "id": scene, "files": files})
    return files


@pytest.fixture()
def folder(tmp_path):
    f = SessionFolder(tmp_path / "S")
    f.write_session_info({"positions_mm": [0, 2, 10], "rig": {"kind": "sim"}})
    return f


def test_readers_follow_the_journal(folder):
    for i in range(3):
        _fake_capture(folder, i)
    _fake_capture(folder, 3, journal=False)  # crashed before its journal line
    assert folder.completed_scenes() == [0, 1, 2]
    assert folder.next_id("scene") == 3
    assert folder.positions_mm == (0.0, 2.0, 10.0)
    views = folder.scene_views(1)
    assert [p.name for p in views] == ["pos0.png", "pos1.png", "pos2.png"]
    assert cv2.imread(str(views[2]))[0, 0, 0] == 12
    assert [p.name for p in folder.scene_depths(1)] == ["depth0.npy", "depth1.npy", "depth2.npy"]
    assert folder.scene_meta(2) == {"id": 2}
    with pytest.raises(SessionFormatError, match="not in the journal"):
        folder.scene_views(3)


def test_torn_last_line_is_ignored(folder):
    _fake_capture(folder, 0)
    with open(folder.journal_path, "ab") as f:
        f.write(b'{"kind":"scene","id":1,"fi')  # power loss mid-write
    assert folder.completed_scenes() == [0]
    report = folder.check()
    assert report.ok and any(p.what == "torn" for p in report.problems)  # reported; nothing counted was lost
    _fake_capture(folder, 1)  # the resumed capture's line must not fuse with the torn one
    assert folder.completed_scenes() == [0, 1]


def test_recover_moves_incomplete_aside_and_check_reports(folder):
    _fake_capture(folder, 0)
    _fake_capture(folder, 1, journal=False)
    report = folder.check()
    assert [p.what for p in report.problems] == ["unjournaled"]
    assert report.ok  # unfinished captures are not damage, only not counted
    moved = folder.recover()
    assert len(moved) == 1 and moved[0].parent == folder.aside_dir
    assert not folder.scene_dir(1).exists()
    assert moved[0].name.startswith("scenes_0001.unfinished.")  # says why it is there
    report = folder.check()
    assert report.problems == [] and report.aside and report.completed["scene"] == [0]
    assert report.files_checked == 7
    # intact, but the interrupted scene was not captured again: not the same as OK
    assert report.ok and report.status == "interrupted" and report.exit_code == 3
    assert report.lines()[-1] == "INTERRUPTED" and report.unfinished == ["scene 0001 was interrupted and not captured again"]
    _fake_capture(folder, 1)  # what --resume does next
    report = folder.check()
    assert report.status == "ok" and report.lines()[-1] == "OK"
    assert [(e.id, e.reason, e.captured_again) for e in report.interruptions] == [(1, "unfinished", True)]
    assert any(x.startswith("  interrupted, then captured again on resume: scene 0001 (crash") for x in report.lines())


def test_check_finds_missing_corrupt_resized_and_hash(folder):
    for i in range(4):
        _fake_capture(folder, i)
    (folder.scene_dir(0) / "pos1.png").unlink()
    (folder.scene_dir(1) / "pos0.png").write_bytes(b"\x89PNG garbage")
    cv2.imwrite(str(folder.scene_dir(2) / "pos2.png"), np.zeros((10, 10, 3), np.uint8))
    d = folder.scene_dir(3) / "pos0.png"
    img = cv2.imread(str(d))
    img[0, 0] = 255 - img[0, 0]
    cv2.imwrite(str(d), img)
    report = folder.check()
    found = {(p.id, p.what) for p in report.problems}
    assert (0, "missing") in found
    assert (1, "hash") in found  # the hash catches it before decoding
    assert (2, "hash") in found
    assert (3, "hash") in found
    assert not report.ok
    assert report.bad_ids == {"scene": [0, 1, 2, 3]}
    text = "\n".join(report.lines())
    assert "re-capture scenes 0000, 0001, 0002, 0003" in text and text.endswith("NOT OK")


def test_check_decodes_when_hash_not_recorded(folder):
    files = _fake_capture(folder, 0, journal=False)
    for f in files:
        f.pop("sha256")
    folder.append_journal({"kind": "scene", "id": 0, "files": files})
    (folder.scene_dir(0) / "pos2.png").write_bytes(b"not a png")
    cv2.imwrite(str(folder.scene_dir(0) / "pos1.png"), np.zeros((5, 5, 3), np.uint8))
    found = {(p.path.split("/")[-1], p.what) for p in folder.check().problems}
    assert found == {("pos2.png", "corrupt"), ("pos1.png", "size")}


def test_discard_retracts_a_scene_for_redo(folder):
    _fake_capture(folder, 0)
    _fake_capture(folder, 1)
    moved = folder.discard("scene", 1)
    assert folder.completed_scenes() == [0] and len(moved) == 1 and not folder.scene_dir(1).exists()
    _fake_capture(folder, 1)
    assert folder.completed_scenes() == [0, 1]
    report = folder.check()
    assert report.ok and not [p for p in report.problems if p.what == "duplicate"]
    lines = [json.loads(x) for x in folder.journal_path.read_text().splitlines()]
    assert [x["kind"] for x in lines] == ["scene", "scene", "discard", "scene"]


def test_not_a_session_and_lock(tmp_path, folder):
    with pytest.raises(SessionFormatError, match="not a session folder"):
        SessionFolder(tmp_path / "nothing").session_info
    with folder.lock():
        with pytest.raises(SessionFormatError, match="another capture is running"):
            with SessionFolder(folder.path).lock():
                pass
    with folder.lock():  # released again
        pass


def test_check_tells_a_redo_from_an_interruption_in_its_output_and_exit_code(tmp_path, capsys):
    """A lab-mode redo (intended, captured again) is OK, exit 0; a scene cut off by Ctrl-C and
    not captured again is INTERRUPTED, exit 3; both are intact, neither is damage (exit 1)."""
    from mbrig.tools.cli import main

    redo, cut = SessionFolder(tmp_path / "redo"), SessionFolder(tmp_path / "cut")
    for f in (redo, cut):
        f.write_session_info({"positions_mm": [0, 2, 10], "rig": {"kind": "real"}, "plan": {"count": None}})
        _fake_capture(f, 0)
        _fake_capture(f, 1)
    redo.discard("scene", 1)  # what `r` does, then the scene is captured again
    _fake_capture(redo, 1)
    _fake_capture(cut, 2, journal=False)  # Ctrl-C mid-scene: the engine moves it aside
    cut.move_aside(cut.scene_dir(2), "interrupted")

    assert main(["session", "check", str(redo.path)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[-1] == "OK" and "  redone with r (intended; the first takes are kept in incomplete/): scene 0001" in out
    assert not [x for x in out if "interrupt" in x], out
    assert main(["session", "check", str(cut.path)]) == 3
    out = capsys.readouterr().out.splitlines()
    assert out[-1] == "INTERRUPTED" and "  interrupted, not captured again: scene 0002 (Ctrl-C or SIGTERM)" in out
    assert any("scene 0002 was interrupted and not captured again" in x and "--resume" in x for x in out)
    assert not [x for x in out if "redone" in x], out
    assert main(["session", "check", "--json", str(cut.path)]) == 3
    data = json.loads(capsys.readouterr().out)
    assert data["status"] == "interrupted" and data["ok"] and data["redone"] == []
    assert [(e["id"], e["reason"], e["captured_again"]) for e in data["interrupted"]] == [(2, "interrupted", False)]
    # resumed: scene 2 captured again; the interruption stays on record, the session is OK
    _fake_capture(cut, 2)
    assert main(["session", "check", str(cut.path)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[-1] == "OK" and "  interrupted, then captured again on resume: scene 0002 (Ctrl-C or SIGTERM)" in out
    # a redo whose new take was cut off is an interruption too
    redo.discard("scene", 1)
    _fake_capture(redo, 1, journal=False)
    redo.move_aside(redo.scene_dir(1), "interrupted")
    assert main(["session", "check", str(redo.path)]) == 3
    assert "scene 0001 was interrupted and not captured again" in capsys.readouterr().out


def test_check_reads_older_aside_names_and_a_short_plan(folder):
    """Names moved aside before reasons were recorded: a journaled discard makes one a redo.
    Fewer scenes than the plan's --count is unfinished too."""
    _fake_capture(folder, 0)
    _fake_capture(folder, 1)
    folder.append_journal({"kind": "discard", "of": "scene", "id": 1})
    folder.aside_dir.mkdir()
    folder.scene_dir(1).rename(folder.aside_dir / "scenes_0001.20261213T150200123456")
    _fake_capture(folder, 1)
    _fake_capture(folder, 2, journal=False)
    folder.scene_dir(2).rename(folder.aside_dir / "scenes_0002.20261213T150300123456")
    (folder.aside_dir / "notes.txt").write_text("the user's own file")
    report = folder.check()
    assert [(e.id, e.reason) for e in report.redos] == [(1, "redo")]
    assert [(e.id, e.reason, e.captured_again) for e in report.interruptions] == [(2, None, False)]
    assert report.status == "interrupted" and "  1 other item(s) in incomplete/ (not moved there by mbrig)" in report.lines()
    _fake_capture(folder, 2)
    folder.write_session_info({**folder.session_info, "plan": {"count": 5}})
    report = folder.check()
    assert report.unfinished == ["the plan asks for 5 scenes, the journal lists 3"] and report.exit_code == 3


def test_readers_follow_every_change_to_the_journal(tmp_path):
    """The parsed journal is reused only while its bytes are unchanged: an append, a discard,
    a rewrite by another process (same length included) and a removal are all seen at once."""
    folder = SessionFolder(tmp_path / "S")
    _fake_capture(folder, 0)
    _fake_capture(folder, 1)
    assert folder.completed_scenes() == [0, 1]
    assert [p.name for p in folder.scene_views(1)] == ["pos0.png", "pos1.png", "pos2.png"]
    folder.discard("scene", 1)
    assert folder.completed_scenes() == [0]
    text = folder.journal_path.read_text()
    folder.journal_path.write_text(text.replace('"id":0', '"id":7', 1))  # same length, another writer
    assert folder.completed_scenes() == [7]
    folder.journal_path.unlink()
    assert folder.completed_scenes() == [] and folder.journal() == []


def test_session_json_has_one_builder_for_every_capture_kind(tmp_path):
    """record_capture starts session.json, keeps the first capture's devices, keeps a later run's
    differing devices in its run entry, and replaces the named entries (plan, board)."""
    folder = SessionFolder(tmp_path / "s")
    sw = {"mbrig": "0.1.0"}
    first = folder.record_capture(None, kind="intrinsics", devices={"rig": {"kind": "sim"}, "camera": {"id": 0},
                                                                    "stage": None},
                                  software=sw, command="capture intrinsics", board={"squares_x": 5})
    assert first["format"] == "mbrig-session/1" and first["rig"] == {"kind": "sim"} and "stage" not in first
    assert [r["kind"] for r in first["runs"]] == ["intrinsics"] and first["board"] == {"squares_x": 5}
    again = folder.record_capture(folder.session_info, kind="scene",
                                  devices={"rig": {"kind": "sim", "port": "socket://x:1"}, "camera": {"id": 0},
                                           "stage": {"serial": 7}},
                                  software={"mbrig": "0.2.0"}, run={"first_scene": 0},
                                  **folder.positions_entry((0, 2, 10)), board={"squares_x": 6})
    assert folder.session_info == again and again["started"] == first["started"]
    assert again["rig"] == {"kind": "sim"} and again["stage"] == {"serial": 7} and again["software"]["mbrig"] == "0.2.0"
    run = again["runs"][-1]
    assert run["kind"] == "scene" and run["first_scene"] == 0 and run["rig"]["port"] == "socket://x:1"
    assert "camera" not in run and again["board"] == {"squares_x": 6} and folder.positions_mm == (0.0, 2.0, 10.0)
