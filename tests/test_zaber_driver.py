"""The real ZaberStage driver against the simulator over a real pty and TCP, through pyserial.

Nothing in pyserial or the driver is patched: faults are injected in the simulated device.
"""

from __future__ import annotations

import _thread
import os
import pty
import signal
import threading
import time

import pytest
import serial

from mbrig.capture import zaber_protocol as zp
from mbrig.capture.errors import (
    OutOfRange,
    StageConnectionError,
    StageFault,
    StageNotHomed,
    StageRejected,
    StageTimeout,
)
from mbrig.sim.zaber.simulator import FaultConfig, ZaberSimulator
from mbrig.capture.stage import Stage, TruePositionSource
from mbrig.capture.zaber import A_LSQ600D, ZaberStage
from mbrig.capture.zaber_link import ZaberLink
from mbrig.capture.zaber_config import LinkConfig, ZaberConfig

#: several seconds or more in all: left out of `make test-fast`
pytestmark = pytest.mark.slow

TS = 20.0  # simulated motion runs 20x faster than real time
RT = 2.0  # reply timeout where a test does not time replies out (2 shared cores can be slow)
USTEP = A_LSQ600D.microstep_mm


def _serve(sim: ZaberSimulator, transport: str) -> str:
    if transport == "pty":
        return sim.start_pty()
    sim.start_tcp("127.0.0.1", 0)
    return sim.url


@pytest.fixture(params=["pty", "tcp"])
def transport(request) -> str:
    return request.param


@pytest.fixture
def sim():
    with ZaberSimulator(time_scale=TS) as s:
        yield s


@pytest.fixture
def homed_stage(sim):
    url = sim.start_pty()
    with ZaberStage(url, ZaberConfig(link=LinkConfig(reply_timeout_s=RT)), time_scale=TS) as stage:
        stage.home()
        yield stage


def test_identify_home_and_moves_to_the_three_baselines(transport):
    with ZaberSimulator(time_scale=TS, initial_position_mm=7.3) as sim:
        url = _serve(sim, transport)
        with ZaberStage(url, ZaberConfig(link=LinkConfig(reply_timeout_s=RT)), time_scale=TS) as stage:
            assert isinstance(stage, Stage) and isinstance(sim, TruePositionSource)
            ident = stage.identity
            assert ident.device_id == 20053 and ident.serial == 123456 and ident.firmware.startswith("7.38")
            assert ident.microstep_mm == pytest.approx(USTEP)
            assert stage.limits.min_mm == 0.0 and stage.limits.max_mm == pytest.approx(600.0, abs=USTEP)
            assert not stage.homed
            stage.home()
            assert stage.homed and sim.true_position_mm() == 0.0 and stage.position_mm() == 0.0
            for target in (0.0, 2.0, 10.0):
                stage.move_to(target)
                assert abs(stage.position_mm() - target) <= USTEP
                assert abs(sim.true_position_mm() - target) <= USTEP
                assert not sim.is_moving()
            stage.move_by(-8.0)
            assert abs(stage.position_mm() - 2.0) <= 2 * USTEP
        for c in sim.commands:  # every command carries a checksum that verifies
            assert c[-3] == ":" and zp.parse_command(c).device == 1


def test_stop_and_thread_cleanup():
    before = {t.ident for t in threading.enumerate()}
    with ZaberSimulator(time_scale=TS, homed=True) as sim:
        with ZaberStage(sim.start_pty(), ZaberConfig(link=LinkConfig(reply_timeout_s=RT)), time_scale=TS) as stage:
            stage.move_to(300.0, wait=False)
            time.sleep(0.05)
            assert sim.is_moving()
            stage.stop()
            assert not sim.is_moving()
            stopped = stage.position_mm()
            assert 0.0 < stopped < 300.0 and abs(sim.true_position_mm() - stopped) <= USTEP
            stage.move_to(5.0)  # the NI flag left by our own stop does not fail the next move
            assert abs(stage.position_mm() - 5.0) <= USTEP
            stage.move_to(300.0, wait=False)
            time.sleep(0.05)
            stage.estop()  # no deceleration: stopped at once
            assert not sim.is_moving() and "NI" in sim.flags()
    time.sleep(0.05)
    leaked = [t for t in threading.enumerate() if t.ident not in before and t.is_alive()]
    assert not leaked, leaked


def test_soft_limits_refuse_without_sending_a_byte(sim):
    url = sim.start_pty()
    with ZaberStage(url, ZaberConfig(soft_limits_mm=(0.0, 20.0), link=LinkConfig(reply_timeout_s=RT)), time_scale=TS) as stage:
        stage.home()
        assert stage.limits.max_mm == 20.0
        sent = sim.bytes_received
        for bad in (20.5, -0.1, 601.0, float("nan"), float("inf")):
            with pytest.raises(OutOfRange, match="nothing was sent|finite"):
                stage.move_to(bad)
        assert sim.bytes_received == sent
        stage.move_to(20.0)
        assert abs(sim.true_position_mm() - 20.0) <= USTEP


def test_moves_refused_before_homing_unless_allowed(sim):
    url = sim.start_pty()
    with ZaberStage(url, ZaberConfig(link=LinkConfig(reply_timeout_s=RT)), time_scale=TS) as stage:
        with pytest.raises(StageNotHomed, match="home"):
            stage.move_to(1.0)
        assert not any("move" in c for c in sim.commands)
    with ZaberStage(url, ZaberConfig(allow_unhomed=True, link=LinkConfig(reply_timeout_s=RT)), time_scale=TS) as stage:
        stage.move_to(1.0)  # relative to wherever the carriage was at power-on
        assert abs(sim.true_position_mm() - (12.5 + 1.0)) <= USTEP


def test_check_homed_asks_the_device_and_the_home_sensor_is_read(sim):
    url = sim.start_pty()
    with ZaberStage(url, ZaberConfig(link=LinkConfig(reply_timeout_s=RT)), time_scale=TS) as stage:
        assert not stage.homed and not stage.check_homed() and stage.home_sensor_triggered() is False
        stage.command("set pos 0")  # another client gives it a reference meanwhile
        assert not stage.homed and stage.check_homed() and stage.homed
        assert stage.home_sensor_triggered() is False  # a declared reference: the sensor was never found
        stage.home()
        assert stage.check_homed() and stage.home_sensor_triggered() is True


def test_unhomed_move_into_the_end_raises_unexpected_limit(sim):
    url = sim.start_pty()
    with ZaberStage(url, ZaberConfig(allow_unhomed=True, link=LinkConfig(reply_timeout_s=RT)), time_scale=TS) as stage:
        with pytest.raises(StageFault) as exc:
            stage.move_to(595.0)  # the carriage started at 12.5 mm: it hits the far end first
        assert exc.value.flag == "WL" and "unexpected limit" in str(exc.value)
        assert not sim.is_moving() and sim.true_position_mm() == pytest.approx(600.0, abs=USTEP)


@pytest.mark.parametrize("fault,flag", [("stall", "FS"), ("limit", "WL"), ("encoder", "FQ")])
def test_motion_faults_raise_typed_errors_with_the_stage_stopped(homed_stage, sim, fault, flag):
    sim.inject(fault)
    with pytest.raises(StageFault) as exc:
        homed_stage.move_to(100.0)
    assert exc.value.flag == flag and flag in str(exc.value) and "\n" not in str(exc.value)
    assert not sim.is_moving()
    assert 1.0 < sim.true_position_mm() < 99.0  # stopped short
    homed_stage.move_to(3.0)  # the next move clears the flag and works
    assert abs(sim.true_position_mm() - 3.0) <= USTEP


def test_interrupted_move_raises_ni(homed_stage, sim):
    homed_stage.move_to(200.0, wait=False)
    homed_stage.command("stop")  # somebody else stops it (as a second client or the knob would)
    with pytest.raises(StageFault) as exc:
        homed_stage.wait_idle()
    assert exc.value.flag == "NI" and not sim.is_moving()


def test_dropped_and_corrupt_query_replies_are_retried(homed_stage, sim):
    homed_stage.reply_timeout_s = 0.5
    homed_stage.move_to(4.0)
    for fault in ("drop_reply", "bad_checksum", "garbage"):
        n = len(sim.commands)
        sim.inject(fault, match="get pos")
        assert abs(homed_stage.position_mm() - 4.0) <= USTEP
        tries = sum(c.startswith("/1 1") and "get pos" in c for c in sim.commands[n:])
        assert tries == (1 if fault == "garbage" else 2), fault  # garbage is skipped, no retry needed


def test_a_query_that_never_gets_a_reply_is_retried_then_raises(homed_stage, sim):
    homed_stage.reply_timeout_s = 0.2
    sim.inject("drop_reply", match="get pos", persistent=True)
    n = len(sim.commands)
    with pytest.raises(StageTimeout, match=r"no valid reply .*`get pos` within 0\.20 s after 3 tries"):
        homed_stage.position_mm()
    assert sum("get pos" in c for c in sim.commands[n:]) == 1 + homed_stage.retries == 3
    sim.clear_faults()
    assert homed_stage.position_mm() == 0.0  # the line is still good


def test_late_reply_is_not_taken_for_the_retry():
    with ZaberSimulator(time_scale=TS, homed=True, faults=FaultConfig(delay_s=0.8)) as sim:
        with ZaberStage(sim.start_pty(), ZaberConfig(link=LinkConfig(reply_timeout_s=0.5)), time_scale=TS) as stage:
            stage.move_to(6.0)
            sim.inject("delay_reply", match="get pos")
            assert abs(stage.position_mm() - 6.0) <= USTEP
            time.sleep(0.5)  # the late reply (old message ID) arrives now; the next query must skip it
            assert stage.get_setting("limit.max") == str(A_LSQ600D.travel_microsteps())


@pytest.mark.parametrize("fault", ["drop_reply", "bad_checksum"])
def test_a_lost_move_reply_is_never_retried_and_the_stage_is_stopped(homed_stage, sim, fault):
    homed_stage.reply_timeout_s = 0.5
    sim.inject(fault, match="move")
    n = len(sim.commands)
    with pytest.raises(StageTimeout):
        homed_stage.move_to(400.0)
    moves = [c for c in sim.commands[n:] if "move" in c]
    assert len(moves) == 1
    time.sleep(0.1)
    assert not sim.is_moving() and any(" stop" in c for c in sim.commands[n:])


def test_ctrl_c_during_a_move_sends_stop():
    # Ctrl-C as Python delivers it, even when the test run itself ignores SIGINT (a background job)
    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        _ctrl_c_during_a_move()
    finally:
        signal.signal(signal.SIGINT, old)


def _ctrl_c_during_a_move() -> None:
    with ZaberSimulator(time_scale=1.0, homed=True) as sim:
        with ZaberStage(sim.start_pty(), ZaberConfig(link=LinkConfig(reply_timeout_s=RT))) as stage:
            timer = threading.Timer(0.2, _thread.interrupt_main)
            timer.start()
            try:
                with pytest.raises(KeyboardInterrupt):
                    stage.move_to(500.0)  # ~10 s at real speed
            finally:
                timer.cancel()
            assert not sim.is_moving()
            assert 0.5 < sim.true_position_mm() < 100.0
            assert any(" stop" in c for c in sim.commands)


def test_disconnect_mid_move_over_tcp_raises_and_reconnects_to_stop():
    with ZaberSimulator(time_scale=TS, homed=True) as sim:
        sim.start_tcp()
        with ZaberStage(sim.url, ZaberConfig(link=LinkConfig(reply_timeout_s=RT)), time_scale=TS) as stage:
            sim.inject("disconnect")
            with pytest.raises(StageConnectionError, match="lost the stage"):
                stage.move_to(500.0)
        assert sim.disconnects == 1
        assert not sim.is_moving() and sim.true_position_mm() < 499.0  # stopped over a new connection


def test_disconnect_over_pty_raises_connection_error():
    with ZaberSimulator(time_scale=TS, homed=True) as sim:
        with ZaberStage(sim.start_pty(), ZaberConfig(link=LinkConfig(reply_timeout_s=RT)), time_scale=TS) as stage:
            sim.inject("disconnect")
            with pytest.raises(StageConnectionError):
                stage.move_to(300.0)


class _PulledAfterWrite(serial.Serial):
    """A real pty port whose far end closes just after a write lands, as a cable pulled between
    the driver's write and its flush (tcdrain) would: the flush then raises termios.error, which
    is no OSError. Only the moment of the disconnect is arranged; the port and the link are real."""

    master_fd = -1

    def write(self, data: bytes) -> int | None:
        written = super().write(data)
        os.close(self.master_fd)
        return written


def test_disconnect_between_write_and_flush_raises_connection_error():
    master, slave = pty.openpty()
    path = os.ttyname(slave)
    link = ZaberLink(path, LinkConfig(reply_timeout_s=RT))
    link.open()
    try:
        link.close()
        port = _PulledAfterWrite(path, baudrate=115200, timeout=0.02)
        port.master_fd = master
        link._port = port  # the link's own port, opened on the same pty, with the disconnect timed
        with pytest.raises(StageConnectionError, match="lost the stage"):
            link.command("get pos", axis=1)
        assert link.broken
    finally:
        link.close()
        os.close(slave)


def test_rejections_carry_the_reason(homed_stage):
    for text, axis, reason in [("move abs 999999999", 1, "BADDATA"), ("frobnicate", 1, "BADCOMMAND"),
                               ("get device.id", 1, "DEVICEONLY"), ("get pos", 2, "BADAXIS"),
                               ("get no.such.setting", 0, "BADCOMMAND")]:
        with pytest.raises(StageRejected) as exc:
            homed_stage.command(text, axis=axis)
        assert exc.value.reason == reason and reason in str(exc.value)


def test_alerts_info_lines_and_continuations_are_never_taken_for_replies(homed_stage, sim):
    homed_stage.set_setting("comm.alert", 1, axis=0)
    for target in (1.0, 2.0, 3.0):
        homed_stage.move_to(target, wait=False)
        time.sleep(0.1)  # the alert for the end of the first leg is queued before our next reply
        homed_stage.wait_idle()  # the one-sided approach's second leg (one more alert)
        assert abs(homed_stage.position_mm() - target) <= USTEP
    assert len(homed_stage.alerts) >= 3 and all(not a.busy for a in homed_stage.alerts)
    help_lines = homed_stage.help()
    assert help_lines and help_lines[0].startswith("COMMANDS")
    names = ("device.id system.serial version version.build device.hw.modified system.axiscount "
             "comm.packet.size.max comm.command.packets.max comm.word.size.max get.settings.max "
             "comm.alert comm.checksum").split()
    reply = homed_stage.command("get " + " ".join(names), axis=0)  # longer than one 80-byte packet
    values = reply.data.split()
    assert len(values) == len(names) and values[0] == "20053" and values[-1] == "1"


def test_speed_and_accel_settings_round_trip(homed_stage):
    homed_stage.set_maxspeed_mm_s(20.0)
    homed_stage.set_accel_mm_s2(150.0)
    assert homed_stage.maxspeed_mm_s() == pytest.approx(20.0, rel=1e-4)
    assert homed_stage.accel_mm_s2() == pytest.approx(150.0, rel=0.01)
    with pytest.raises(OutOfRange):
        homed_stage.set_maxspeed_mm_s(1e6)
    homed_stage.move_to(8.0)
    assert abs(homed_stage.position_mm() - 8.0) <= USTEP


def test_no_device_on_the_line_times_out_with_a_clear_message():
    # a pty with nobody answering: a real port, no device behind it
    import os
    import tty

    master, slave = os.openpty()
    tty.setraw(slave)
    try:
        with pytest.raises(StageTimeout, match="no valid reply .* check power"):
            ZaberStage(os.ttyname(slave), ZaberConfig(link=LinkConfig(reply_timeout_s=0.1, retries=0))).open()
    finally:
        os.close(master)
        os.close(slave)


def test_faults_armed_at_start_fire_once():
    with ZaberSimulator(time_scale=TS, homed=True, faults=FaultConfig(armed=("stall",))) as sim:
        with ZaberStage(sim.start_pty(), ZaberConfig(link=LinkConfig(reply_timeout_s=RT)), time_scale=TS) as stage:
            with pytest.raises(StageFault):
                stage.move_to(50.0)
            stage.move_to(50.0)
            assert abs(sim.true_position_mm() - 50.0) <= USTEP
    with pytest.raises(ValueError):
        FaultConfig(armed=("meteor",))


@pytest.mark.parametrize("field, value, says", [
    ("device", 0, "device address 0 must be 1-99"), ("device", 100, "must be 1-99"), ("device", 1.5, "must be 1-99"),
    ("reply_timeout_s", 0.0, "reply timeout 0.0 s"), ("reply_timeout_s", float("nan"), "reply timeout nan s"),
    ("reply_timeout_s", "0.5", "reply timeout '0.5' s"), ("retries", -1, "retries -1"), ("retries", 1.0, "retries 1.0"),
    ("baudrate", 0, "baud rate 0"),
])
def test_a_bad_line_setting_is_refused_from_python_too(field, value, says):
    """LinkConfig checks itself, so a ZaberLink or restore_on_port (which take one) called from Python refuses what
    the CLI refuses."""
    from mbrig.errors import UsageError

    with pytest.raises(UsageError, match=says.replace(".", r"\.").replace("(", r"\(")):
        LinkConfig(**{field: value})
    assert LinkConfig(device=99, reply_timeout_s=2, retries=0).device == 99  # the edges are allowed
    with pytest.raises(UsageError, match="time_scale 0"):
        ZaberStage("/nonexistent/port", ZaberConfig(), time_scale=0)
