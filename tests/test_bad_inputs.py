"""Every bad input of issue 14 (rig.json, board.toml, journal / meta.json / session.json, a refused
capture start) gives a non-zero exit, at most 2 lines on stderr, no traceback, and writes nothing."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from mbrig.calibrate.rectify import compute_rectification
from mbrig.fileio import sha256_file
from mbrig.formats.board import BoardSpec, load_board_spec
from mbrig.formats.errors import BoardSpecError, RigFileError, SessionFormatError
from mbrig.formats.rigfile import Rig, load_rig, rig_from_dict
from mbrig.formats.session import SessionFolder
from mbrig.tools.cli import main

K = [[150.0, 0.0, 79.5], [0.0, 150.0, 59.5], [0.0, 0.0, 1.0]]
CENTRES = [[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [10.0, 0.0, 0.0]]


def _tree(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _refused(capsys, argv: list[str], root: Path, *needles: str) -> str:
    """Run argv; it must fail with <= 2 stderr lines, no traceback, naming ``needles``, and leave ``root`` as it was."""
    before = _tree(root) if root.exists() else None
    rc = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc != 0, argv
    assert 1 <= len(err) <= 2 and not any("Traceback" in e for e in err), err
    for n in needles:
        assert n in err[-1], (n, err)
    assert (_tree(root) if root.exists() else None) == before, "a refused command wrote something"
    return err[-1]


def _rig_dict() -> dict:
    rect = compute_rectification(Rig.from_camera(np.array(K), np.zeros(5), (160, 120)), CENTRES)
    rig = Rig(size=(160, 120), K=K, dist=[0.0] * 5, stage_axis=[1.0, 0.0, 0.0], stage_scale=1.0,
              positions_mm=[0.0, 2.0, 10.0], camera_centres_mm=CENTRES, baselines_mm=[2.0, 10.0],
              view_rotations=[np.eye(3).tolist()] * 3, R_rect=rect.R_rect, K_rect=rect.K_rect,
              rect_size=tuple(rect.rect_size), mirrored=rect.mirrored, alpha=0.0)
    return rig.to_dict()


NAN = float("nan")


@pytest.mark.parametrize("field, value", [
    ("view_rotations", [[1, 2]]),
    ("view_rotations", [np.eye(3).tolist(), (2 * np.eye(3)).tolist(), np.eye(3).tolist()]),  # not orthonormal
    ("view_rotations", [np.eye(3).tolist(), np.diag([1.0, 1.0, -1.0]).tolist(), np.eye(3).tolist()]),  # a reflection
    ("dist", [0.1, 0.2]),
    ("rect_size", [-160, 120]),
    ("rect_size", [160.5, 120]),
    ("size", [160]),
    ("K_rect", [[NAN] * 3] * 3),
    ("K", [[150.0, 0.0, 79.5], [0.0, math.inf, 59.5], [0.0, 0.0, 1.0]]),
    ("R_rect", [[1, 0, 0], [0, 1, 0]]),
    ("baselines_mm", [2.0]),  # two per three views
    ("baselines_mm", [2.0, -10.0]),
    ("stage_axis", [1.0, 1.0, 0.0]),
    ("version", "1"),
    ("version", 99),
    ("mirrored", "no"),
])
def test_bad_rig_fields_are_one_line_naming_file_and_field(tmp_path, capsys, field, value):
    d = _rig_dict()
    d[field] = value
    rig_path = tmp_path / "S" / "rig.json"
    rig_path.parent.mkdir()
    rig_path.write_text(json.dumps(d).replace("NaN", "NaN").replace("Infinity", "Infinity"))
    with pytest.raises(RigFileError) as e:
        load_rig(rig_path)
    assert str(rig_path) in str(e.value) and "\n" not in str(e.value)
    assert field in str(e.value) or (field == "version" and "version" in str(e.value))
    _refused(capsys, ["rectify", str(rig_path.parent)], tmp_path, str(rig_path))


def test_the_good_rig_and_a_migrated_one_still_read():
    rig = rig_from_dict(_rig_dict())
    assert rig.baselines_mm == [2.0, 10.0] and rig.rect_size == (160, 120)
    old = {"baselines_mm": [2.0, 10.0], "K_rect": K, "rect_size": [160, 120]}  # version 0, no format
    assert rig_from_dict(old, require_camera=False).version == 0


BAD_BOARDS = {
    "squares_x = 11.5": "squares_x",
    "square_mm = inf": "square_mm",
    'legacy = "no"': "legacy",
    'dictionary = "CharucoBoard"': "dictionary",
    'squares_x = "eleven"': "squares_x",
    'squares_x = 200\nsquares_y = 200\ndictionary = "DICT_ARUCO_ORIGINAL"': "20000 markers",
    "marker_mm = 20.0": "marker_mm",
    "square_mm = -1": "square_mm",
    "squares_y = 2": "squares_y",
    "squares_x = true": "squares_x",
}


@pytest.mark.timeout(30)
@pytest.mark.parametrize("text", list(BAD_BOARDS))
def test_bad_board_specs_are_one_line(tmp_path, capsys, text):
    spec = tmp_path / "board.toml"
    spec.write_text(text + "\n")
    with pytest.raises(BoardSpecError) as e:
        load_board_spec(spec)
    assert BAD_BOARDS[text] in str(e.value) and str(spec) in str(e.value) and "\n" not in str(e.value)
    out = tmp_path / "out"
    _refused(capsys, ["board", "make", "--spec", str(spec), "--out", str(out / "board.png")], tmp_path, BAD_BOARDS[text])
    assert not out.exists()


def test_good_boards_still_pass():
    assert BoardSpec(20, 20, 4.0, 3.2, "DICT_4X4_1000").squares_x == 20
    assert BoardSpec(squares_x=32, squares_y=32, dictionary="DICT_ARUCO_ORIGINAL").dictionary == "DICT_ARUCO_ORIGINAL"
    assert BoardSpec(64, 32, dictionary="DICT_ARUCO_ORIGINAL").squares_x == 64  # 1024 markers: exactly enough
    with pytest.raises(BoardSpecError, match="1040 markers"):
        BoardSpec(65, 32, dictionary="DICT_ARUCO_ORIGINAL")


def _session(root: Path) -> Path:
    """A hand-made one-scene session: session.json, scenes/0000/pos{0,1,2}.png + meta.json, journal."""
    d = root / "scenes" / "0000"
    d.mkdir(parents=True)
    files = []
    for k in range(3):
        cv2.imwrite(str(d / f"pos{k}.png"), np.full((120, 160, 3), 40 * k, np.uint8))
        files.append({"path": f"scenes/0000/pos{k}.png", "sha256": sha256_file(d / f"pos{k}.png"), "width": 160, "height": 120})
    (d / "meta.json").write_text(json.dumps({"views": [{"view": k, "file": f"pos{k}.png", "commanded_mm": p}
                                                       for k, p in enumerate((0.0, 2.0, 10.0))]}))
    files.append({"path": "scenes/0000/meta.json", "sha256": sha256_file(d / "meta.json")})
    (root / "session.json").write_text(json.dumps({"format": "mbrig-session/1", "positions_mm": [0.0, 2.0, 10.0],
                                                   "plan": {"positions_mm": [0.0, 2.0, 10.0], "count": 1}}))
    (root / "journal.jsonl").write_text(json.dumps({"kind": "scene", "id": 0, "files": files}) + "\n")
    return root


def test_the_hand_made_session_is_fine(tmp_path, capsys):
    s = _session(tmp_path / "S")
    assert main(["session", "check", str(s)]) == 0
    assert SessionFolder(s).scene_views(0)[0] == s / "scenes" / "0000" / "pos0.png"


def _edit_journal(s: Path, change) -> None:
    entry = json.loads((s / "journal.jsonl").read_text())
    change(entry)
    (s / "journal.jsonl").write_text(json.dumps(entry) + "\n")


@pytest.mark.parametrize("what, change, needle", [
    ("dotdot", lambda e: e["files"][0].update(path="../outside/pos0.png"), "(..)"),
    ("absolute", lambda e: e["files"][0].update(path="/etc/passwd"), "absolute"),
    ("id -1", lambda e: e.update(id=-1), "id -1"),
    ("id x1", lambda e: e.update(id="x1"), "id 'x1'"),
    ("id bool", lambda e: e.update(id=True), "id True"),
    ("files nope", lambda e: e.update(files="nope"), "files 'nope'"),
    ("file entry", lambda e: e.update(files=[3]), "files: entry 3"),
    ("width", lambda e: e["files"][0].update(width="160"), "width"),
])
def test_bad_journal_lines_are_refused_naming_file_and_line(tmp_path, capsys, what, change, needle):
    s = _session(tmp_path / "S")
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "pos0.png").write_bytes((s / "scenes" / "0000" / "pos0.png").read_bytes())  # hashes would match
    _edit_journal(s, change)
    with pytest.raises(SessionFormatError) as e:
        SessionFolder(s).completed_scenes()
    assert f"{s / 'journal.jsonl'} line 1" in str(e.value) and needle in str(e.value), str(e.value)
    _refused(capsys, ["session", "check", str(s)], tmp_path, "journal.jsonl line 1")
    (s / "rig.json").write_text(json.dumps(_rig_dict()))
    _refused(capsys, ["rectify", str(s)], tmp_path, "journal.jsonl line 1")
    assert not (s / "rectified").exists()


def test_a_symlink_escaping_the_session_is_refused(tmp_path, capsys):
    s = _session(tmp_path / "S")
    (tmp_path / "elsewhere").mkdir()
    (s / "link").symlink_to(tmp_path / "elsewhere")
    _edit_journal(s, lambda e: e["files"][0].update(path="link/pos0.png"))
    _refused(capsys, ["session", "check", str(s)], tmp_path, "outside the session folder")


@pytest.mark.parametrize("change, needle", [
    (lambda i: i.update(positions_mm=["../../x", 2, 10]), "positions_mm"),
    (lambda i: i["plan"].update(positions_mm=[0, None, 10]), "plan.positions_mm"),
    (lambda i: i["plan"].update(count=-3), "plan.count"),
])
def test_bad_session_json_is_refused(tmp_path, capsys, change, needle):
    s = _session(tmp_path / "S")
    info = json.loads((s / "session.json").read_text())
    change(info)
    (s / "session.json").write_text(json.dumps(info))
    _refused(capsys, ["session", "check", str(s)], tmp_path, "session.json", needle)
    _refused(capsys, ["session", "info", str(s)], tmp_path, "session.json", needle)


def test_bad_meta_json_paths_are_refused(tmp_path):
    s = _session(tmp_path / "S")
    meta = s / "scenes" / "0000" / "meta.json"
    meta.write_text(json.dumps({"views": [{"view": 0, "file": "../../../etc/passwd", "commanded_mm": 0.0}]}))
    with pytest.raises(SessionFormatError) as e:
        SessionFolder(s).scene_meta(0)
    assert str(meta) in str(e.value) and "(..)" in str(e.value)


SIM = ["--rig", "sim", "--width", "160", "--height", "120", "--time-scale", "100"]


@pytest.mark.timeout(120)
def test_a_refused_start_leaves_nothing(tmp_path, capsys):
    out = tmp_path / "X"
    _refused(capsys, ["capture", "scenes", *SIM, "--count", "1", "--positions", "0,2,700", "--out", str(out)],
             tmp_path, "700", "--positions")
    assert not out.exists()
    _refused(capsys, ["capture", "stage", *SIM, "--positions", "0,2,700", "--out", str(out)],
             tmp_path, "700")
    assert not out.exists()


@pytest.mark.timeout(120)
def test_a_refused_resume_leaves_the_session_exactly_as_it_was(tmp_path, capsys):
    s = _session(tmp_path / "S")
    info = json.loads((s / "session.json").read_text())
    info["rig"] = {"kind": "sim", "preset": "small-objects", "seed": 0}
    (s / "session.json").write_text(json.dumps(info))
    _refused(capsys, ["capture", "scenes", *SIM, "--count", "2", "--positions", "0,2,10", "--soft-limits=0,5",
                      "--resume", "--out", str(s)], tmp_path, "10", "0..5")
    assert not (s / ".lock").exists()
