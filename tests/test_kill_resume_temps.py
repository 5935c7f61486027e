"""Temp files: recognisable names, removed (with one line) by capture --resume, a rectify rerun and a
training resume, reported by `session check`; kill -9 mid-write of capture, rectify and train, then
resume / rerun: no *.tmp anywhere, and the result byte-identical to an uninterrupted run."""

from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from mbrig.calibrate.rectify import compute_rectification
from mbrig.fileio import atomic_write_bytes, find_stale_temps, is_temp_name, remove_stale_temps
from mbrig.formats.rigfile import Rig, save_rig
from mbrig.formats.session import SessionFolder
from mbrig.tools.cli import main

#: several seconds or more in all: left out of `make test-fast`
pytestmark = pytest.mark.slow

torch.set_num_threads(1)

SIM = ["--rig", "sim", "--width", "160", "--height", "120", "--time-scale", "100", "--positions", "0,2,10"]
K = [[150.0, 0.0, 79.5], [0.0, 150.0, 59.5], [0.0, 0.0, 1.0]]

# A child process that runs `mbrig ARGS` and SIGKILLs itself when it is about to rename the
# NTH complete temp file onto a file called NAME: the temp is fully written, the rename not done.
KILLER = """
import os, signal, sys
name, nth = sys.argv[1], int(sys.argv[2])
real, seen = os.replace, [0]
def replace(src, dst, *a, **k):
    if os.path.basename(os.fspath(dst)) == name:
        seen[0] += 1
        if seen[0] == nth:
            os.kill(os.getpid(), signal.SIGKILL)
    return real(src, dst, *a, **k)
os.replace = replace
from mbrig.tools.cli import main
sys.exit(main(sys.argv[3:]))
"""


def _killed(tmp_path: Path, name: str, nth: int, argv: list[str]) -> int:
    script = tmp_path / "killer.py"
    script.write_text(KILLER)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, str(script), name, str(nth), *argv], env=env,
                          capture_output=True, text=True, timeout=300)
    return proc.returncode


def _tree(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _tmps(root: Path) -> list[Path]:
    return [p for p in root.rglob("*") if p.name.endswith(".tmp")]


def test_temp_names_are_recognisable_and_removed_with_one_line(tmp_path, caplog):
    seen: list[str] = []
    real = os.replace

    def spy(src, dst):
        seen.append(os.path.basename(src))
        return real(src, dst)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(os, "replace", spy)
        atomic_write_bytes(tmp_path / "last.pt", b"x")
    assert len(seen) == 1 and is_temp_name(seen[0]) and seen[0].startswith(".last.pt.mbrig-") and seen[0].endswith(".tmp")
    assert not is_temp_name(".last.pt.tmp") and not is_temp_name("last.pt") and not is_temp_name(".0001.tmp")
    (tmp_path / "a").mkdir()
    stale = [tmp_path / ".last.pt.mbrig-abc123.tmp", tmp_path / "a" / ".L.png.mbrig-x_y.tmp"]
    for p in stale:
        p.write_bytes(b"half")
    (tmp_path / "a" / ".user.tmp").write_bytes(b"not ours")
    assert find_stale_temps(tmp_path) == sorted(stale)
    with caplog.at_level(logging.WARNING):
        assert sorted(remove_stale_temps(tmp_path, "run")) == sorted(stale)
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 1 and "removed 2 stale temporary file(s)" in lines[0] and str(tmp_path) in lines[0]
    assert (tmp_path / "a" / ".user.tmp").exists() and find_stale_temps(tmp_path) == []
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        assert remove_stale_temps(tmp_path) == []
    assert caplog.records == []  # nothing said when there was nothing to remove


@pytest.fixture(scope="module")
def captured(tmp_path_factory) -> Path:
    """A 3-scene virtual-rig session whose capture was killed mid-write of scene 1's pos1.png,
    then resumed; and (its twin) the same capture uninterrupted."""
    base = tmp_path_factory.mktemp("cap")
    killed = base / "killed"
    argv = ["capture", "scenes", *SIM, "--count", "3", "--out", str(killed)]
    assert _killed(base, "pos1.png", 2, argv) == -9
    assert _tmps(killed), "the kill should leave a temp file behind"
    assert main(["capture", "scenes", *SIM, "--count", "3", "--resume", "--out", str(killed)]) == 0
    ref = base / "ref"
    assert main(["capture", "scenes", *SIM, "--count", "3", "--out", str(ref)]) == 0
    return base


@pytest.mark.timeout(300)
def test_capture_killed_mid_write_resumes_without_temps(captured, capsys):
    killed, ref = captured / "killed", captured / "ref"
    assert _tmps(killed) == []
    folder, other = SessionFolder(killed), SessionFolder(ref)
    assert folder.completed_scenes() == other.completed_scenes() == [0, 1, 2]
    for i in range(3):  # (not the same bytes: the virtual camera renders from the stage's true position at grab time)
        assert [p.name for p in folder.scene_views(i)] == [p.name for p in other.scene_views(i)] == ["pos0.png", "pos1.png", "pos2.png"]
    assert [e["id"] for e in folder.journal()] == [0, 1, 2]
    assert main(["session", "check", str(killed)]) == 0


def _rig_for(session: Path) -> Path:
    centres = [[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [10.0, 0.0, 0.0]]
    rect = compute_rectification(Rig.from_camera(np.array(K), np.zeros(5), (160, 120)), centres)
    rig = Rig(size=(160, 120), K=K, dist=[0.0] * 5, stage_axis=[1.0, 0.0, 0.0], stage_scale=1.0,
              positions_mm=[0.0, 2.0, 10.0], camera_centres_mm=centres, baselines_mm=[2.0, 10.0],
              view_rotations=[np.eye(3).tolist()] * 3, R_rect=rect.R_rect, K_rect=rect.K_rect,
              rect_size=tuple(rect.rect_size), mirrored=rect.mirrored, alpha=0.0)
    save_rig(rig, session / "rig.json")
    return session / "rig.json"


@pytest.mark.timeout(300)
@pytest.mark.parametrize("name, nth", [("L.png", 2), ("R1.png", 1), ("rectify.json", 1)])
def test_rectify_killed_mid_write_reruns_byte_identical(captured, tmp_path, name, nth, caplog):
    ref = tmp_path / "ref"
    shutil.copytree(captured / "ref", ref)
    _rig_for(ref)
    assert main(["rectify", str(ref), "--workers", "1"]) == 0
    s = tmp_path / "S"
    shutil.copytree(captured / "ref", s)
    _rig_for(s)
    assert _killed(tmp_path, name, nth, ["rectify", str(s), "--workers", "1"]) == -9
    assert _tmps(s / "rectified"), "the kill should leave a temp file behind"
    # the capture is intact; the rectified set the kill left (a scene without L.png, or none yet) is
    # unfinished: 3, as an interrupted capture
    assert main(["session", "check", str(s)]) == 3
    assert "stale temporary file" in "".join(capsys_lines(s))
    with caplog.at_level(logging.WARNING):
        assert main(["rectify", str(s), "--workers", "1"]) == 0
    assert any("removed 1 stale temporary file" in r.getMessage() for r in caplog.records)
    assert _tmps(s) == []
    assert _tree(s / "rectified") == _tree(ref / "rectified")


def capsys_lines(session: Path) -> list[str]:
    """`session check`'s report lines (the library call behind the command)."""
    return SessionFolder(session).check().lines()


@pytest.mark.timeout(300)
def test_rectify_rerun_redoes_a_corrupt_scene(captured, tmp_path, caplog):
    s = tmp_path / "S"
    shutil.copytree(captured / "ref", s)
    _rig_for(s)
    assert main(["rectify", str(s), "--workers", "1"]) == 0
    good = _tree(s / "rectified")
    r1 = s / "rectified" / "0001" / "R1.png"
    r1.write_bytes(r1.read_bytes()[: len(r1.read_bytes()) // 2])  # truncated
    depth = s / "rectified" / "0002" / "depth.png"
    data = bytearray(depth.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one flipped byte inside the image data: the chunk CRC fails
    depth.write_bytes(bytes(data))
    with caplog.at_level(logging.WARNING):
        assert main(["rectify", str(s), "--workers", "1"]) == 0
    assert any("corrupt" in r.getMessage() and "0001" in r.getMessage() and "0002" in r.getMessage()
               for r in caplog.records)
    assert _tree(s / "rectified") == good


TRAIN = ["--model", "multi", "--encoder", "resnet18", "--size", "64x128", "--batch", "1", "--epochs", "1",
         "--workers", "0", "--threads", "1", "--log-every", "1", "--no-progress", "--checkpoint-every", "1"]


@pytest.fixture(scope="module")
def layered(tmp_path_factory) -> Path:
    from mbrig.train.virtual_sets import write_layered_set

    return write_layered_set(tmp_path_factory.mktemp("data") / "lay", 4, size=(256, 128), seed=5)


@pytest.mark.timeout(300)
def test_train_killed_mid_checkpoint_resumes_bit_exact(layered, tmp_path, caplog):
    run = tmp_path / "killed"
    argv = ["train", "--data", str(layered), "--out", str(run), *TRAIN]
    assert _killed(tmp_path, "last.pt", 2, argv) == -9
    left = _tmps(run)
    assert len(left) == 1 and left[0].name.startswith(".last.pt.mbrig-"), left
    with caplog.at_level(logging.WARNING):
        assert main(["train", "--resume", str(run), "--no-progress"]) == 0
    assert sum("removed 1 stale temporary file" in r.getMessage() for r in caplog.records) == 1
    assert _tmps(run) == []
    ref = tmp_path / "ref"
    assert main(["train", "--data", str(layered), "--out", str(ref), *TRAIN]) == 0
    a = torch.load(ref / "model.pt", map_location="cpu", weights_only=True)["model"]
    b = torch.load(run / "model.pt", map_location="cpu", weights_only=True)["model"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.timeout(300)
def test_train_restart_removes_temps_and_a_corrupt_image_is_named_upfront(layered, tmp_path, capsys):
    data = tmp_path / "lay"
    shutil.copytree(layered, data)
    run = tmp_path / "run"
    run.mkdir()
    (run / ".last.pt.mbrig-dead01.tmp").write_bytes(b"\0" * 1000)  # a start killed mid-write
    bad = data / "rectified" / "0002" / "R2.png"
    bad.write_bytes(bad.read_bytes()[:-40])
    assert main(["train", "--data", str(data), "--out", str(run), *TRAIN]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) <= 2 and str(bad) in err[-1] and "Traceback" not in "".join(err), err
    shutil.copy(layered / "rectified" / "0002" / "R2.png", bad)
    assert main(["train", "--data", str(data), "--out", str(run), *TRAIN, "--epochs", "1"]) == 0
    assert _tmps(run) == []
    assert json.loads((run / "train_config.json").read_text())
