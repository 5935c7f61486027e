"""`mbrig stage ...` end to end: a simulator process in one "shell", commands in another."""

from __future__ import annotations

import os
import queue
import re
import select
import signal
import subprocess
import sys
import threading

import pytest

from mbrig.sim.zaber.simulator import FaultConfig, ZaberSimulator
from mbrig.tools.cli import main

#: several seconds or more in all: left out of `make test-fast`
pytestmark = pytest.mark.slow

MBRIG = [sys.executable, "-m", "mbrig"]


def _start_sim(*args: str) -> tuple[subprocess.Popen, str]:
    proc = subprocess.Popen([*MBRIG, "stage", "simulate", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    ready, _, _ = select.select([proc.stdout], [], [], 60)
    if not ready:
        proc.kill()
        raise AssertionError("simulator printed nothing in 60 s")
    line = proc.stdout.readline().strip()
    m = re.fullmatch(r"(PTY|TCP) (\S+)", line)
    assert m, f"unexpected first line {line!r}"
    url = m.group(2) if m.group(1) == "PTY" else f"socket://{m.group(2)}"
    return proc, url


def _stop_sim(proc: subprocess.Popen) -> int:
    proc.send_signal(signal.SIGINT)
    try:
        return proc.wait(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def _stage(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*MBRIG, "stage", *args], capture_output=True, text=True, timeout=60)


@pytest.mark.timeout(120)
def test_done_when_scenario_over_tcp():
    proc, url = _start_sim("--tcp", "127.0.0.1:0", "--time-scale", "20")
    try:
        assert url.startswith("socket://127.0.0.1:")
        r = _stage("home", "--port", url, "--time-scale", "20")
        assert r.returncode == 0, r.stderr
        r = _stage("move", "10", "--port", url, "--time-scale", "20")
        assert r.returncode == 0, r.stderr
        r = _stage("pos", "--port", url)
        assert r.returncode == 0 and r.stdout.strip() == "10.000 mm", (r.stdout, r.stderr)
    finally:
        assert _stop_sim(proc) == 0


def _line_reader(stream) -> "queue.Queue[str]":
    """Lines of ``stream`` as they come, read on a thread (select() cannot see what a text
    stream has already buffered)."""
    lines: queue.Queue[str] = queue.Queue()

    def pump() -> None:
        for line in stream:
            lines.put(line)
        lines.put("")

    threading.Thread(target=pump, daemon=True).start()
    return lines


def _line_with(lines: "queue.Queue[str]", text: str, timeout_s: float = 30.0) -> str:
    while True:
        try:
            line = lines.get(timeout=timeout_s)
        except queue.Empty:
            raise AssertionError(f"the simulator printed no line with {text!r} in {timeout_s} s") from None
        if not line:
            raise AssertionError(f"the simulator ended before printing {text!r}")
        if text in line:
            return line.strip()


@pytest.mark.timeout(120)
def test_faults_armed_at_run_time_from_stdin():
    proc = subprocess.Popen([*MBRIG, "stage", "simulate", "--tcp", "127.0.0.1:0", "--homed", "--time-scale", "20",
                             "--stdin-faults"], stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        assert proc.stdin is not None and proc.stdout is not None
        ready, _, _ = select.select([proc.stdout], [], [], 60)
        assert ready, "simulator printed nothing in 60 s"
        url = "socket://" + proc.stdout.readline().split()[1]
        errors = _line_reader(proc.stderr)
        r = _stage("move", "5", "--port", url, "--time-scale", "20")
        assert r.returncode == 0, r.stderr
        proc.stdin.write("meteor\nencoder\n")
        proc.stdin.flush()
        assert "unknown fault 'meteor'" in _line_with(errors, "meteor")
        assert _line_with(errors, "armed") == "armed encoder (once)"
        r = _stage("move", "20", "--port", url, "--time-scale", "20")
        assert r.returncode != 0 and "FQ" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
        r = _stage("move", "20", "--port", url, "--time-scale", "20")  # fired once: the next move works
        assert r.returncode == 0 and r.stdout.strip() == "20.000 mm", r.stderr
    finally:
        assert _stop_sim(proc) == 0


@pytest.mark.timeout(120)
def test_a_faulted_move_prints_one_line_and_fails_over_pty():
    proc, url = _start_sim("--pty", "--homed", "--faults", "stall", "--time-scale", "20")
    try:
        assert url.startswith("/dev/")
        r = _stage("move", "10", "--port", url, "--time-scale", "20")
        assert r.returncode != 0
        err = r.stderr.strip().splitlines()
        assert len(err) == 1 and "FS" in err[0] and "stalled" in err[0], r.stderr
        assert "Traceback" not in r.stderr
    finally:
        assert _stop_sim(proc) == 0


def _main_lines(capsys, *argv: str) -> tuple[int, list[str], list[str]]:
    rc = main(list(argv))
    cap = capsys.readouterr()
    return rc, cap.out.strip().splitlines(), cap.err.strip().splitlines()


def test_info_warnings_and_stop_in_process(capsys):
    with ZaberSimulator(time_scale=20.0, homed=True, faults=FaultConfig(armed=("encoder",))) as sim:
        url = sim.start_pty()
        rc, out, err = _main_lines(capsys, "stage", "move", "30", "--port", url, "--time-scale", "20")
        assert rc != 0 and len(err) == 1 and "FQ" in err[0] and "encoder" in err[0]
        rc, out, _ = _main_lines(capsys, "stage", "info", "--port", url)
        assert rc == 0 and any("A-LSQ600D" in x for x in out) and any("FQ" in x for x in out)
        assert "reference   yes (no WR flag); limit.home.triggered 1" in out, out
        rc, out, _ = _main_lines(capsys, "stage", "warnings", "--clear", "--port", url)
        assert rc == 0 and out[0].startswith("FQ")
        rc, out, _ = _main_lines(capsys, "stage", "warnings", "--port", url)
        assert out == ["no warning flags"]
        rc, out, _ = _main_lines(capsys, "stage", "stop", "--port", url)
        assert rc == 0 and out[0].startswith("stopped at")
        rc, _, err = _main_lines(capsys, "stage", "move", "700", "--port", url)
        assert rc != 0 and len(err) == 1 and err[0].startswith("mbrig: error:") and "outside" in err[0]
        before = sim.true_position_mm()
        rc, out, _ = _main_lines(capsys, "stage", "move", "-2", "--by", "--port", url, "--time-scale", "20")
        assert rc == 0 and abs(sim.true_position_mm() - (before - 2.0)) < 0.002
        assert out == [f"{sim.true_position_mm():.3f} mm"]


def test_rig_config_sets_microstep_and_soft_limits_and_flags_override_it(tmp_path, capsys):
    from mbrig.capture.zaber_profile import A_LSQ600D

    ustep = A_LSQ600D.microstep_mm * 1.002  # a microstep 0.2 % larger than the catalogue's
    cfg = tmp_path / "rig.toml"
    cfg.write_text(f"[stage]\nmicrostep_mm = {ustep!r}\nsoft_limits_mm = [0.0, 8.0]\n")
    with ZaberSimulator(time_scale=20.0, homed=True) as sim:
        url = sim.start_pty()
        common = ["--port", url, "--time-scale", "20", "--rig-config", str(cfg)]
        rc, out, _ = _main_lines(capsys, "stage", "info", *common)
        assert rc == 0 and any(f"microstep {ustep * 1e3:.6f} um" in x for x in out), out
        assert any("limits      0.000 .. 8.000 mm" in x for x in out), out
        sent = sim.bytes_received
        rc, _, err = _main_lines(capsys, "stage", "move", "10", *common)
        assert rc != 0 and len(err) == 1 and "soft limits 0.000..8.000 mm" in err[0], err
        rc, out, _ = _main_lines(capsys, "stage", "move", "5", *common)
        assert rc == 0 and out == ["5.000 mm"]
        # the config's microstep sets the steps sent: on the simulated (catalogue) stage 5 "mm" of
        # 1.002x larger microsteps are 5 / 1.002 true mm
        assert abs(sim.true_position_mm() - 5.0 / 1.002) < 2 * A_LSQ600D.microstep_mm
        rc, out, _ = _main_lines(capsys, "stage", "move", "10", *common, "--soft-limits", "0,20")  # the flag wins
        assert rc == 0 and out == ["10.000 mm"] and sim.bytes_received > sent
    bad = tmp_path / "bad.toml"
    for text, needle in [("[stage]\nmicrostep = 1\n", "unknown [stage] key(s) microstep"),
                         ("[stage]\nsoft_limits_mm = [5, 1]\n", "low < high"),
                         ("[stage\n", "not valid TOML")]:
        bad.write_text(text)
        rc, _, err = _main_lines(capsys, "stage", "pos", "--port", "/dev/null-no-such", "--rig-config", str(bad))
        assert rc != 0 and len(err) == 1 and needle in err[0] and str(bad) in err[0], err


def test_bad_input_gives_one_line(capsys):
    for argv, needle in [(["stage", "pos", "--port", "socket://127.0.0.1:1"], "cannot open"),
                         (["stage", "move", "1", "--port", "/dev/null-no-such", "--soft-limits", "x"], "--soft-limits"),
                         (["stage", "simulate", "--pty", "--faults", "meteor"], "meteor"),
                         (["stage", "pos", "--port", "/dev/null-no-such", "--reply-timeout", "0"], "--reply-timeout"),
                         (["stage"], "name an action")]:
        rc, _, err = _main_lines(capsys, *argv)
        assert rc != 0 and len(err) == 1 and needle in err[0], (argv, err)


@pytest.mark.timeout(60)
def test_sigkill_of_the_simulator_is_seen_as_a_lost_line(capsys):
    proc, url = _start_sim("--tcp", "127.0.0.1:0", "--homed")
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=20)
    rc, _, err = _main_lines(capsys, "stage", "pos", "--port", url, "--reply-timeout", "0.2")
    assert rc != 0 and len(err) == 1 and "cannot open" in err[0], err
