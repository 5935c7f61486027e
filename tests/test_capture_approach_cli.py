"""`mbrig capture` takes `--profile` and `--approach-mm` as `mbrig stage` does, on the real rig
(the simulator on a pty stands in for the stage, a video file for the webcam) and on the virtual
rig, and meta.json records the approach each scene was captured with."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from mbrig.capture.zaber_profile import A_LSQ600D
from mbrig.formats.session import SessionFolder
from mbrig.tools.cli import main

SIM = ["--rig", "sim", "--time-scale", "20", "--width", "320", "--height", "240", "--settle-ms", "0", "--clean"]


def _video(path: Path, frames: int = 24) -> Path:
    import cv2
    import numpy as np

    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30, (64, 48))
    for i in range(frames):
        writer.write(np.full((48, 64, 3), 8 * i, np.uint8))
    writer.release()
    return path


def _approach(out: Path, scene: int = 0) -> dict:
    return json.loads((out / "scenes" / f"{scene:04d}" / "meta.json").read_text())["approach"]


def _move_targets(commands: list[str]) -> list[int]:
    return [int(c.split()[-1].split(":")[0]) for c in commands if " move abs " in c]


@pytest.mark.timeout(90)
def test_real_rig_capture_takes_profile_and_approach_mm(tmp_path, capsys):
    from mbrig.sim.zaber.simulator import ZaberSimulator

    video = _video(tmp_path / "cam.avi")
    ustep = A_LSQ600D.microstep_mm
    with ZaberSimulator(time_scale=20.0, homed=True) as sim:
        base = ["capture", "scenes", "--port", sim.start_pty(), "--camera", str(video), "--width", "64",
                "--height", "48", "--settle-ms", "0", "--count", "1", "--positions", "2"]
        before = len(sim.commands)
        assert main(base + ["--profile", "a-lsq600d", "--approach-mm", "1.5", "--out", str(tmp_path / "A")]) == 0
        targets = _move_targets(sim.commands[before:])
        # 12.5 mm (power-on) down to 2 mm: already from above, so straight there; then the view is taken
        assert targets[-1] == round(2.0 / ustep)
        before = len(sim.commands)
        assert main(base + ["--positions", "5", "--approach-mm", "1.5", "--out", str(tmp_path / "B")]) == 0
        # 2 mm up to 5 mm: past it by 1.5 mm, then back down
        assert _move_targets(sim.commands[before:])[-2:] == [round(5.0 / ustep) + round(1.5 / ustep), round(5.0 / ustep)]
        before = len(sim.commands)
        assert main(base + ["--positions", "8", "--approach-mm", "0", "--out", str(tmp_path / "C")]) == 0
        assert _move_targets(sim.commands[before:]) == [round(8.0 / ustep)]  # straight up to it
        capsys.readouterr()
        assert main(base + ["--profile", "nope", "--out", str(tmp_path / "D")]) != 0
        err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
        assert len(err) == 1 and "--profile" in err[0] and "A-LSQ600D" in err[0], err
        assert main(base + ["--approach-mm", "60", "--out", str(tmp_path / "E")]) != 0
        err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
        assert len(err) == 1 and "--approach-mm 60" in err[0], err
    assert _approach(tmp_path / "A") == {"side": "from above (the last motion is toward home)", "overshoot_mm": 1.5}
    assert _approach(tmp_path / "C") == {"side": "direct", "overshoot_mm": 0.0}
    assert SessionFolder(tmp_path / "A").session_info["stage"]["identity"]["name"] == "A-LSQ600D"
    for refused in ("D", "E"):
        assert not (tmp_path / refused / "session.json").exists()


@pytest.mark.timeout(90)
def test_virtual_rig_capture_uses_the_same_approach_setting(tmp_path, capsys):
    assert main(["capture", "scenes", *SIM, "--count", "1", "--approach-mm", "2", "--profile", "A-LSQ600D",
                 "--out", str(tmp_path / "A")]) == 0
    assert main(["capture", "scenes", *SIM, "--count", "1", "--approach-mm", "0", "--out", str(tmp_path / "B")]) == 0
    assert main(["capture", "scenes", *SIM, "--count", "1", "--out", str(tmp_path / "C")]) == 0
    capsys.readouterr()
    assert _approach(tmp_path / "A")["overshoot_mm"] == 2.0
    assert _approach(tmp_path / "B") == {"side": "direct", "overshoot_mm": 0.0}
    assert _approach(tmp_path / "C")["overshoot_mm"] == A_LSQ600D.approach_overshoot_mm  # the profile's default
    assert SessionFolder(tmp_path / "A").check().ok


@pytest.mark.parametrize("mode", ["scenes", "stage", "intrinsics"])
def test_capture_help_names_profile_and_approach_mm(mode, capsys):
    with pytest.raises(SystemExit):
        main(["capture", mode, "--help"])
    out = capsys.readouterr().out
    assert "--profile" in out and "--approach-mm" in out and "one-sided approach" in out


def test_capture_docs_name_profile_and_approach_mm():
    text = (Path(__file__).resolve().parents[1] / "docs" / "capture.md").read_text()
    assert "`--profile NAME`" in text and "`--approach-mm MM`" in text and '"approach"' in text


@pytest.mark.timeout(90)
def test_stage_calibration_captures_record_the_approach(tmp_path, capsys):
    out = tmp_path / "S"
    sim = ["--rig", "sim", "--time-scale", "20", "--settle-ms", "0"]
    assert main(["capture", "stage", *sim, "--positions", "0:2:2", "--poses", "1", "--approach-mm", "1",
                 "--out", str(out)]) == 0
    capsys.readouterr()
    meta = json.loads((out / "calib" / "stage" / "0000" / "meta.json").read_text())
    assert meta["approach"] == {"side": "from above (the last motion is toward home)", "overshoot_mm": 1.0}
