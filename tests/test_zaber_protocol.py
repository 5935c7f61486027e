"""Zaber ASCII message formatting/parsing, checksums, units, and the trapezoidal motion model."""

from __future__ import annotations

import math

import pytest

from mbrig.capture import zaber_protocol as zp
from mbrig.sim.zaber.motion import Motion, move_time_s, plan_phases
from mbrig.capture.zaber import A_LSQ600D, StageProfile


def test_checksum_makes_the_byte_sum_zero():
    for body in ["1 1 07 move abs 20160", "01 1 07 OK IDLE -- 0", "", "0 0"]:
        cc = zp.checksum(body)
        assert (sum(body.encode()) + cc) % 256 == 0
        assert 0 <= cc <= 255


def test_format_command_has_id_and_uppercase_checksum():
    raw = zp.format_command(1, 1, 7, "move abs 20160")
    assert raw.startswith(b"/1 1 07 move abs 20160:") and raw.endswith(b"\n")
    cc = raw.decode().strip().split(":")[1]
    assert cc == cc.upper() and len(cc) == 2
    assert int(cc, 16) == zp.checksum("1 1 07 move abs 20160")
    with pytest.raises(ValueError):
        zp.format_command(1, 1, 100, "")


def test_parse_command_variants():
    c = zp.parse_command("/1 1 07 move abs 20160:" + f"{zp.checksum('1 1 07 move abs 20160'):02X}")
    assert (c.device, c.axis, c.msg_id, c.words) == (1, 1, 7, ("move", "abs", "20160"))
    assert zp.parse_command("/").words == () and zp.parse_command("/").device == 0
    assert zp.parse_command("/1 home").axis == 0  # one number: the device
    with pytest.raises(zp.ParseError):
        zp.parse_command("/1 1 07 get pos:00")  # wrong checksum


def test_reply_round_trip_with_and_without_checksum():
    for csum in (False, True):
        line = zp.format_reply(1, 1, 42, True, True, "WR", "1234", csum)
        msg = zp.parse_message(line)
        assert msg == zp.Reply(1, 1, 42, True, True, "WR", "1234")
    rj = zp.parse_message(zp.format_reply(1, 0, 3, False, False, "--", "BADCOMMAND", True))
    assert isinstance(rj, zp.Reply) and not rj.ok and rj.data == "BADCOMMAND"


def test_corrupt_checksum_is_rejected():
    line = zp.format_reply(1, 1, 5, True, False, "--", "100", True)
    body, cc = line[1:].rsplit(":", 1)
    bad = f"@{body}:{(int(cc, 16) + 1) % 256:02X}"
    with pytest.raises(zp.ParseError):
        zp.parse_message(bad)


def test_info_alert_and_reply_are_distinguished():
    info = zp.parse_message("#01 1 05 cont 3 4 5")
    alert = zp.parse_message(zp.format_alert(1, 1, False, "FS", "", True))
    reply = zp.parse_message("@01 1 05 OK IDLE -- 1 2 \\")
    assert isinstance(info, zp.Info) and info.is_continuation and info.msg_id == 5
    assert isinstance(alert, zp.Alert) and alert.flag == "FS" and not alert.busy
    assert isinstance(reply, zp.Reply) and reply.continues
    with pytest.raises(zp.ParseError):
        zp.parse_message("garbage @ here")


def test_split_data_marks_continuations():
    data = " ".join(str(10**6 + i) for i in range(30))
    packets = zp.split_data(data, 40)
    assert len(packets) > 1
    assert all(p.endswith(" \\") for p in packets[:-1]) and not packets[-1].endswith("\\")
    assert all(len(p) <= 40 for p in packets)
    joined = " ".join(p[:-2] if p.endswith(" \\") else p for p in packets)
    assert joined == data


def test_highest_flag_prefers_faults():
    assert zp.highest_flag({"WR", "NI", "FS"}) == "FS"
    assert zp.highest_flag({"NI", "WR"}) == "WR"
    assert zp.highest_flag(set()) == "--"
    assert "FS" in zp.FAULT_FLAGS and "WR" not in zp.FAULT_FLAGS


def test_speed_and_accel_units():
    # Zaber: maxspeed data = microsteps/s x 1.6384; accel data = microsteps/s^2 x 1.6384 / 10000
    assert zp.speed_to_data(10000) == 16384
    assert zp.data_to_speed(16384) == pytest.approx(10000)
    assert zp.accel_to_data(1e6) == 164
    assert zp.data_to_accel(zp.accel_to_data(2e6)) == pytest.approx(2e6, rel=1e-3)


def test_profile_units():
    assert A_LSQ600D.travel_mm == 600.0
    assert A_LSQ600D.travel_microsteps() == round(600.0 / A_LSQ600D.microstep_mm)
    assert A_LSQ600D.microstep_mm_at(128) == pytest.approx(A_LSQ600D.microstep_mm / 2)
    assert A_LSQ600D.with_microstep(0.5e-3).microstep_mm == 0.5e-3
    with pytest.raises(ValueError):
        StageProfile("bad", travel_mm=0, microstep_mm=1e-3)


@pytest.mark.parametrize("dist", [5.0, 100.0, 5000.0, -3000.0])
def test_trapezoid_ends_at_target_within_limits(dist):
    vmax, amax = 1000.0, 4000.0
    phases = plan_phases(0.0, 0.0, dist, vmax, amax)
    m = Motion(0.0, 0.0, 0.0, tuple(phases), dist)
    assert m.duration == pytest.approx(move_time_s(dist, vmax, amax), rel=1e-9)
    ts = [m.duration * k / 200 for k in range(201)]
    xs = [m.state_at(t)[0] for t in ts]
    vs = [m.state_at(t)[1] for t in ts]
    assert max(abs(v) for v in vs) <= vmax + 1e-6
    assert xs[-1] == dist
    # integrating the phases lands on the target (continuity at the end)
    x_end, v_end = Motion(0.0, 0.0, 0.0, tuple(phases), math.nan).state_at(m.duration - 1e-12)
    assert x_end == pytest.approx(dist, abs=1e-6) and abs(v_end) < 1e-6 * amax + 1e-6
    assert all((b - a) * math.copysign(1, dist) >= -1e-9 for a, b in zip(xs, xs[1:]))  # monotone


def test_retarget_while_moving_reverses_smoothly():
    vmax, amax = 1000.0, 4000.0
    # moving forward at full speed, new target behind: decelerate, then come back
    phases = plan_phases(500.0, 1000.0, 0.0, vmax, amax)
    m = Motion(0.0, 500.0, 1000.0, tuple(phases), 0.0)
    x_far = max(m.state_at(m.duration * k / 400)[0] for k in range(401))
    assert x_far == pytest.approx(500.0 + 1000.0**2 / (2 * amax), rel=1e-3)  # overshoot = stopping distance
    x_end, v_end = Motion(0.0, 500.0, 1000.0, tuple(phases), math.nan).state_at(m.duration - 1e-12)
    assert x_end == pytest.approx(0.0, abs=1e-6)
