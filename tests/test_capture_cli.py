"""`mbrig capture` and `mbrig session` on the virtual rig: the capture process killed with
SIGKILL at random points and resumed, the lab mode on stdin, calibration captures, one-line
errors, and `session check` finding damage."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mbrig.formats.session import SessionFolder
from mbrig.fileio import sha256_file
from mbrig.tools.cli import main

#: several seconds or more in all: left out of `make test-fast`
pytestmark = pytest.mark.slow

SIM = ["--rig", "sim", "--time-scale", "20", "--width", "320", "--height", "240", "--settle-ms", "20", "--clean"]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}


def _mbrig(*args: str, stdin: str | None = None, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mbrig", *args], input=stdin, capture_output=True, text=True,
                          timeout=timeout, env=ENV)


def _journal_ids(folder: SessionFolder) -> list[int]:
    if not folder.journal_path.exists():
        return []
    return [json.loads(x)["id"] for x in folder.journal_path.read_text().splitlines() if x.strip()]


@pytest.mark.timeout(120)
def test_sigkill_at_random_points_then_resume_yields_exactly_the_plan(tmp_path):
    out = tmp_path / "S"
    folder = SessionFolder(out)
    cmd = [sys.executable, "-m", "mbrig", "capture", "scenes", *SIM, "--seed", "4", "--count", "5", "--out", str(out)]
    rng = random.Random(20261213)
    kills = 0
    partial: list[str] = []  # scene folders a kill left unfinished
    for round_, sig in enumerate([signal.SIGKILL, signal.SIGTERM, signal.SIGKILL, signal.SIGKILL]):
        proc = subprocess.Popen(cmd + (["--resume"] if round_ else []), stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE, text=True, env=ENV)
        # Wait until this run has made some progress (or a random while at start-up), then kill.
        target = len(_journal_ids(folder)) + rng.choice([0, 1])
        t0 = time.monotonic()
        while proc.poll() is None and time.monotonic() - t0 < 30:
            if len(_journal_ids(folder)) >= target and (target or folder.path.joinpath("scenes").exists()):
                break
            time.sleep(0.01)
        time.sleep(rng.uniform(0.0, 0.3))
        if proc.poll() is None:
            proc.send_signal(sig)
            kills += sig == signal.SIGKILL
        _, err = proc.communicate(timeout=30)
        if sig == signal.SIGTERM and proc.returncode != 0:  # `kill`: stops like Ctrl-C, one line
            assert proc.returncode == 130 and "interrupted" in err and "--resume" in err and "Traceback" not in err
        journaled = set(_journal_ids(folder))
        partial += [p.name for p in out.glob("scenes/*") if int(p.name) not in journaled]
    assert kills >= 2
    done = _mbrig("capture", "scenes", *SIM, "--seed", "4", "--count", "5", "--out", str(out), "--resume", timeout=90)
    assert done.returncode == 0, done.stderr
    assert folder.completed_scenes() == [0, 1, 2, 3, 4]
    ids = _journal_ids(folder)
    assert sorted(ids) == [0, 1, 2, 3, 4]  # none duplicated
    report = folder.check()
    assert report.ok and report.problems == [], report.lines()
    for i in range(5):
        d = folder.scene_dir(i)
        assert sorted(p.name for p in d.iterdir()) == [
            "depth0.npy", "depth1.npy", "depth2.npy", "meta.json", "pos0.png", "pos1.png", "pos2.png"]
        meta = folder.scene_meta(i)
        for v in meta["views"]:
            assert sha256_file(d / v["file"]) == v["sha256"]
            assert sha256_file(d / v["depth_file"]) == v["depth_sha256"]
    assert len(list(out.glob("scenes/*"))) == 5  # nothing partial left among the scenes
    assert len(report.aside) >= len(partial)  # every unfinished scene was moved aside, not counted
    # each was an interruption (a kill, or SIGTERM), none a redo, and each was captured again
    assert not report.redos and all(e.reason in ("unfinished", "interrupted") for e in report.interruptions)
    assert all(e.captured_again for e in report.interruptions) and report.status == "ok"
    assert main(["session", "check", str(out)]) == 0


@pytest.mark.timeout(60)
def test_cli_capture_check_info_and_damage(tmp_path, capsys):
    out = tmp_path / "S"
    assert main(["capture", "scenes", *SIM, "--count", "2", "--serpentine", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "captured 2 scenes (0000..0001)" in text and "mbrig session check" in text
    assert main(["session", "check", str(out)]) == 0
    assert capsys.readouterr().out.strip().endswith("OK")
    assert main(["session", "info", str(out)]) == 0
    assert "positions 0, 2, 10 mm" in capsys.readouterr().out
    # the session is complete: asking for the same total again captures nothing
    assert main(["capture", "scenes", *SIM, "--count", "2", "--resume", "--out", str(out)]) == 0
    assert "nothing left to capture" in capsys.readouterr().out
    # a resume on the virtual rig with another seed would mix scene sets: refused
    assert main(["capture", "scenes", *SIM, "--count", "3", "--seed", "9", "--resume", "--out", str(out)]) == 2
    assert "rig seed 0" in capsys.readouterr().err
    # without --resume the folder is refused
    assert main(["capture", "scenes", *SIM, "--count", "2", "--out", str(out)]) == 2
    assert "add --resume" in capsys.readouterr().err
    # damage: a view rewritten, a depth map deleted, an unfinished scene folder
    (out / "scenes/0001/pos1.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")
    (out / "scenes/0000/depth2.npy").unlink()
    (out / "scenes/0002").mkdir()
    assert main(["session", "check", str(out)]) == 1
    report = capsys.readouterr().out
    assert "scenes/0001/pos1.png: hash" in report and "scenes/0000/depth2.npy: missing" in report
    assert "re-capture scenes 0000, 0001" in report and "scenes/0002: unjournaled" in report
    assert "--resume" in report and report.strip().endswith("NOT OK")


@pytest.mark.timeout(60)
@pytest.mark.parametrize(
    "args, message",
    [
        (["capture", "scenes", "--out", "{out}"], "--port is needed"),
        (["capture", "scenes", *SIM, "--positions", "0,a", "--out", "{out}"], "--positions"),
        (["capture", "scenes", *SIM, "--positions", "0,2,2", "--out", "{out}"], "repeated"),
        (["capture", "scenes", *SIM, "--preset", "moon", "--out", "{out}"], "moon"),
        (["capture", "scenes", *SIM, "--faults", "gremlins", "--out", "{out}"], "--faults"),
        (["capture", "scenes", "--port", "/dev/nonexistent-tty", "--out", "{out}"], "/dev/nonexistent-tty"),
        (["capture", "intrinsics", "--port", "/dev/ttyUSB9", "--out", "{out}"], "--board"),
        (["capture", "scenes", "--resume", *SIM, "--out", "{out}"], "nothing to resume"),
        (["session", "check", "{out}"], "not a session folder"),
        (["capture"], "name a mode"),
        (["session"], "name an action"),
        (["capture", "scenes", *SIM, "--width", "333", "--strict", "--out", "{out}"], "strict"),
        (["capture", "scenes", *SIM, "--microstep-mm", "0.0005", "--out", "{out}"], "--microstep-mm is for the real rig"),
        (["capture", "scenes", *SIM, "--soft-limits", "0,x", "--out", "{out}"], "--soft-limits"),
        (["capture", "intrinsics", *SIM, "--count", "0", "--out", "{out}"], "--count must be >= 1"),
        (["capture", "stage", *SIM, "--poses", "0", "--out", "{out}"], "--poses must be >= 1"),
    ],
)
def test_bad_input_is_one_line_and_non_zero(tmp_path, capsys, args, message):
    out = str(tmp_path / "S")
    code = main([a.replace("{out}", out) for a in args])
    err = capsys.readouterr().err.strip()
    assert code != 0
    assert err.startswith("mbrig: error:") and message in err and "Traceback" not in err
    assert len(err.splitlines()) == 1, err


@pytest.mark.timeout(60)
def test_lab_mode_enter_redo_quit(tmp_path, capsys):
    out = tmp_path / "S"
    r = _mbrig("capture", "scenes", *SIM, "--out", str(out), stdin="\n\nr\n\nx\nq\n")
    assert r.returncode == 0, r.stderr
    assert "scene 0001 discarded; capturing it again" in r.stderr and "unknown input 'x'" in r.stderr
    folder = SessionFolder(out)
    assert folder.completed_scenes() == [0, 1, 2]
    kinds = [json.loads(x)["kind"] for x in folder.journal_path.read_text().splitlines()]
    assert kinds == ["scene", "scene", "discard", "scene", "scene"]
    report = folder.check()
    assert report.ok and report.problems == [] and len(report.aside) == 1
    # the redo is intended and done: OK (exit 0), said as a redo, not as an interruption
    assert [(e.id, e.reason, e.captured_again) for e in report.redos] == [(1, "redo", True)]
    assert not report.interruptions and report.status == "ok"
    assert main(["session", "check", str(out)]) == 0
    text = capsys.readouterr().out
    assert text.strip().endswith("OK") and "redone with r" in text
    assert "interrupt" not in text and "incomplete capture" not in text, text


@pytest.mark.timeout(90)
def test_calibration_captures_on_the_virtual_rig(tmp_path, capsys):
    out = tmp_path / "S"
    sim = ["--rig", "sim", "--time-scale", "20", "--settle-ms", "0"]
    assert main(["capture", "stage", *sim, "--positions", "0:4:2", "--poses", "2", "--out", str(out)]) == 0
    assert main(["capture", "intrinsics", *sim, "--count", "3", "--out", str(out)]) == 0
    text = capsys.readouterr()
    assert "kept 3 intrinsics frames" in text.out and "coverage" in text.out
    # one camera mode per session: scenes at another frame size are refused
    assert main(["capture", "scenes", *sim, "--width", "320", "--height", "240", "--count", "1", "--out", str(out)]) == 2
    assert "was captured at 640x480" in capsys.readouterr().err
    folder = SessionFolder(out)
    info = folder.session_info
    assert info["stage_calibration"]["positions_mm"] == [0.0, 2.0, 4.0]
    assert info["board"]["squares_x"] > 0 and info["rig"]["kind"] == "sim"
    assert folder.stage_captures() == [0, 1]
    meta = folder.stage_meta(1)
    assert [v["commanded_mm"] for v in meta["views"]] == [0.0, 2.0, 4.0]
    assert [p.name for p in folder.stage_views(1)] == ["pos0.png", "pos1.png", "pos2.png"]
    images = folder.intrinsics_images()
    assert [p.name for p in images] == ["0000.png", "0001.png", "0002.png"]
    side = json.loads(images[0].with_suffix(".json").read_text())
    assert side["corners"] >= 12 and set(side["sample"]) == {"x", "y", "size", "skew"}
    report = folder.check()
    assert report.ok and report.problems == []
    assert report.completed == {"scene": [], "intrinsics": [0, 1, 2], "stage": [0, 1]}
    assert Path(out / "calib/stage/0001/meta.json").is_file()


@pytest.mark.timeout(60)
def test_real_rig_path_with_a_stage_on_a_pty_and_a_video_file(tmp_path, capsys):
    """The real-rig command: ZaberStage on a pty (the simulator stands in for the stage) and
    OpenCVCamera reading a video file written with cv2.VideoWriter (in for the webcam)."""
    import cv2
    import numpy as np

    from mbrig.sim.zaber.simulator import ZaberSimulator

    video = tmp_path / "cam.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 30, (64, 48))
    for i in range(24):
        writer.write(np.full((48, 64, 3), 8 * i, np.uint8))
    writer.release()
    out = tmp_path / "S"
    with ZaberSimulator(time_scale=20.0) as sim:  # faster than the driver assumes: its timeouts are only generous
        port = sim.start_pty()
        args = ["capture", "scenes", "--port", port, "--camera", str(video), "--home", "--width", "64", "--height", "48",
                "--settle-ms", "0", "--count", "2", "--out", str(out)]
        assert main(args) == 0
        captured = capsys.readouterr()
        assert "captured 2 scenes" in captured.out
        assert "device controls" in captured.err  # a file has no exposure to lock: said so
        # a new run reads the file from its start: 2 + 9 frames a scene, so it runs dry in the
        # third scene of this run: a clear camera error, that scene discarded
        assert main(args[:-3] + ["5", "--out", str(out), "--resume"]) == 2
        err = capsys.readouterr().err
        assert "delivered no frame" in err and "scene 0004 discarded" in err and "--resume" in err
        assert not sim.is_moving()
    folder = SessionFolder(out)
    assert folder.completed_scenes() == [0, 1, 2, 3]
    info = folder.session_info
    assert info["rig"]["kind"] == "real" and info["camera"]["kind"] == "file"
    assert info["camera"]["readback"]["width"] == 64
    report = folder.check()
    assert report.ok and report.problems == []


@pytest.mark.timeout(60)
def test_real_rig_soft_limits_and_microstep_override(tmp_path, capsys):
    """`--soft-limits` refuses a plan position outside them before the stage moves at all;
    `--microstep-mm` overrides the profile's microstep size and is recorded in session.json."""
    import cv2
    import numpy as np

    from mbrig.sim.zaber.simulator import ZaberSimulator
    from mbrig.capture.zaber_profile import A_LSQ600D

    video = tmp_path / "cam.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 30, (64, 48))
    for i in range(12):
        writer.write(np.full((48, 64, 3), 8 * i, np.uint8))
    writer.release()
    with ZaberSimulator(time_scale=20.0, homed=True) as sim:
        base = ["capture", "scenes", "--port", sim.start_pty(), "--camera", str(video), "--width", "64", "--height", "48",
                "--settle-ms", "0", "--count", "1"]
        assert main(base + ["--soft-limits", "0,5", "--out", str(tmp_path / "A")]) != 0
        err = [line for line in capsys.readouterr().err.splitlines() if "error" in line]
        assert len(err) == 1 and "--positions 10 mm" in err[0] and "0..5 mm" in err[0], err
        assert not any("move" in c for c in sim.commands)
        assert main(base + ["--soft-limits", "5,0", "--out", str(tmp_path / "A")]) != 0
        assert "soft limits" in capsys.readouterr().err
        rig_toml = tmp_path / "rig.toml"
        rig_toml.write_text("[stage]\nsoft_limits_mm = [0.0, 5.0]\n")  # the same limits from the rig config
        assert main(base + ["--rig-config", str(rig_toml), "--out", str(tmp_path / "A")]) != 0
        assert "--positions 10 mm: outside the stage's travel 0..5 mm" in capsys.readouterr().err
        ustep = A_LSQ600D.microstep_mm * 1.001
        assert main(base + ["--microstep-mm", repr(ustep), "--out", str(tmp_path / "B")]) == 0
        capsys.readouterr()
    info = SessionFolder(tmp_path / "B").session_info
    assert info["stage"]["identity"]["microstep_mm"] == pytest.approx(ustep, rel=1e-12)
    assert SessionFolder(tmp_path / "B").completed_scenes() == [0]


@pytest.mark.timeout(60)
def test_bench_capture_smoke(capsys):
    assert main(["bench", "capture", "--scenes", "1", "--time-scale", "20", "--settle-ms", "0"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[-1].startswith("SUMMARY capture: engine ") and "physical minimum" in lines[-1]


@pytest.mark.timeout(60)
def test_ctrl_c_stops_discards_and_says_how_to_resume(tmp_path):
    out = tmp_path / "S"
    folder = SessionFolder(out)
    # the child gets Ctrl-C as a terminal delivers it, even when this test run ignores SIGINT (a background job)
    proc = subprocess.Popen([sys.executable, "-m", "mbrig", "capture", "scenes", *SIM, "--count", "50", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    t0 = time.monotonic()
    while not _journal_ids(folder) and time.monotonic() - t0 < 40:
        time.sleep(0.01)
    time.sleep(0.15)  # into the next scene
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err
    last = err.strip().splitlines()[-1]
    assert last.startswith("mbrig: error: interrupted: stage stopped") and "--resume" in last
    assert "Traceback" not in err
    done = folder.completed_scenes()
    assert done and done == list(range(len(done)))
    # only complete scenes are left among the scenes: the unfinished one was moved aside
    assert sorted(p.name for p in out.glob("scenes/*")) == [folder.id_name(i) for i in done]
    report = folder.check()
    assert report.ok and report.problems == []
    # an interruption, not a redo: INTERRUPTED, exit 3 (intact; --resume finishes it)
    assert not report.redos and all(e.reason == "interrupted" and not e.captured_again for e in report.interruptions)
    assert report.status == "interrupted" and report.exit_code == 3
    assert main(["session", "check", str(out)]) == 3


@pytest.mark.timeout(60)
def test_a_port_given_with_the_virtual_rig_is_named_as_unused(tmp_path, capsys):
    """--rig sim runs its own simulated stage; a --port given as well is said to be unused."""
    assert main(["capture", "scenes", *SIM, "--port", "/dev/ttyUSB7", "--count", "1", "--out", str(tmp_path / "S")]) == 0
    err = capsys.readouterr().err
    assert "--port /dev/ttyUSB7 is not used with --rig sim" in err
    assert SessionFolder(tmp_path / "S").completed_scenes() == [0]


def _video(path: Path, frames: int, size: tuple[int, int] = (64, 48)) -> Path:
    """A small MJPG video that OpenCVCamera reads in for the webcam."""
    import cv2
    import numpy as np

    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30, size)
    for i in range(frames):
        writer.write(np.full((size[1], size[0], 3), 8 * i % 256, np.uint8))
    writer.release()
    return path


@pytest.mark.timeout(60)
def test_an_unhomed_real_stage_is_refused_before_the_first_scene(tmp_path, capsys, monkeypatch):
    """A stage with no reference (WR) ends `capture scenes` / `capture stage` at the start, in one
    line naming the port and what to do, before the lab-mode prompt and before anything moves;
    a new session folder is not left behind, an existing session is not touched."""
    import io

    from mbrig.sim.zaber.simulator import ZaberSimulator

    video = _video(tmp_path / "cam.avi", 40)
    out = tmp_path / "S"
    cam = ["--camera", str(video), "--width", "64", "--height", "48", "--settle-ms", "0"]
    with ZaberSimulator(time_scale=20.0, homed=False) as sim:
        port = sim.start_pty()
        monkeypatch.setattr(sys, "stdin", io.StringIO("\n\nq\n"))  # the person at the rig: Enter, Enter, q
        for argv in (["capture", "scenes", "--port", port, *cam, "--out", str(out)],  # lab mode
                     ["capture", "scenes", "--port", port, *cam, "--count", "2", "--out", str(out)],
                     ["capture", "stage", "--port", port, *cam, "--positions", "0:2:1", "--out", str(out)]):
            assert main(argv) == 2
            err = capsys.readouterr().err.strip().splitlines()
            assert len(err) == 1 and err[0].startswith("mbrig: error:") and "not homed" in err[0], err
            assert port in err[0] and "WR" in err[0] and f"mbrig stage home --port {port}" in err[0] and "--home" in err[0]
            assert not out.exists()  # an aborted start leaves nothing
        assert not [c for c in sim.commands if " move " in c or c.split(":")[0].endswith(" home")]
        # --home homes first, then captures
        assert main(["capture", "scenes", "--port", port, *cam, "--count", "1", "--home", "--out", str(out)]) == 0
    before = {p.name: p.read_bytes() for p in (out / "session.json", out / "journal.jsonl")}
    with ZaberSimulator(time_scale=20.0, homed=False) as sim:  # power-cycled: no reference again
        port = sim.start_pty()
        assert main(["capture", "scenes", "--port", port, *cam, "--count", "2", "--resume", "--out", str(out)]) == 2
        assert f"mbrig stage home --port {port}" in capsys.readouterr().err
        assert {p.name: p.read_bytes() for p in (out / "session.json", out / "journal.jsonl")} == before
        assert sorted(p.name for p in out.iterdir()) == ["journal.jsonl", "scenes", "session.json"]  # no stray .lock


@pytest.mark.timeout(60)
def test_each_camera_warning_is_printed_once(tmp_path):
    """A size the camera does not offer: one warning line (not a log line as well); with
    --strict one error line. Run in a fresh process, where the command's logging is set up."""
    code = ("import sys; from mbrig.tools.cli import main; "
            f"sim = {SIM!r}; "
            f"a = main(['capture', 'scenes', *sim, '--width', '333', '--count', '1', '--out', {str(tmp_path / 'A')!r}]); "
            "print('---', file=sys.stderr); "
            f"b = main(['capture', 'scenes', *sim, '--width', '333', '--strict', '--count', '1', '--out', {str(tmp_path / 'B')!r}]); "
            "sys.exit(10 * a + b)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, env=ENV)
    assert r.returncode == 2, r.stderr  # a = 0, b = 2
    plain, strict = r.stderr.split("---\n")
    assert plain.count("333x240 not offered") == 1, plain
    assert "mbrig: warning: camera: 333x240 not offered by the camera; it chose 320x240" in plain
    assert strict.count("333x240 not offered") == 1, strict
    assert strict.strip().startswith("mbrig: error:") and len(strict.strip().splitlines()) == 1, strict
