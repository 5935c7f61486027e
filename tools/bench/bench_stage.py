"""``mbrig bench stage``: what the driver's safety costs on the line, against raw pyserial.

Both run in this process against one simulated stage on a pty:

* query round trip: the driver's ``position_mm()`` (IDs, checksums, reply matching) against a
  raw pyserial write + readline of ``/1 1 get pos``;
* move overhead: wall time of ``move_to()`` (clear warnings, move, poll until IDLE, read
  warnings and position back) minus the simulator's planned motion time, against a raw loop
  that sends the move and polls the empty command until IDLE.
"""

from __future__ import annotations

import argparse
import statistics
import time

import serial

from mbrig.capture.zaber import ZaberStage
from mbrig.errors import UsageError
from mbrig.sim.zaber.motion import move_time_s
from mbrig.sim.zaber.simulator import ZaberSimulator

__all__ = ["HELP", "DESCRIPTION", "EPILOG", "register", "run"]

HELP = "driver round-trip latency and move overhead vs. raw pyserial on a simulated stage"
DESCRIPTION = __doc__
EPILOG = "example:\n  mbrig bench stage --queries 300 --moves 10\n"


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--queries", type=int, default=300, help="round trips per method (default 300)")
    parser.add_argument("--moves", type=int, default=10, help="moves per method (default 10)")
    parser.add_argument("--time-scale", type=float, default=5.0, help="simulator time scale (default 5)")


def _raw_query(port, body: str) -> bytes:
    port.write(b"/" + body.encode() + b"\n")
    return port.readline()


def _raw_move(port, target: int) -> None:
    _raw_query(port, f"1 1 move abs {target}")
    while b"BUSY" in _raw_query(port, "1 1"):
        time.sleep(0.01)


def run(args: argparse.Namespace) -> int:
    if args.queries < 1 or args.moves < 1 or not args.time_scale > 0:
        raise UsageError(f"--queries and --moves must be >= 1 and --time-scale > 0, got "
                         f"{args.queries}, {args.moves}, {args.time_scale:g}")
    with ZaberSimulator(time_scale=args.time_scale, homed=True) as sim:
        url = sim.start_pty()
        raw = serial.serial_for_url(url, baudrate=115200, timeout=1.0)
        raw.reset_input_buffer()
        raw_t = []
        for _ in range(args.queries):
            t0 = time.perf_counter()
            reply = _raw_query(raw, "1 1 get pos")
            raw_t.append(time.perf_counter() - t0)
            assert reply.startswith(b"@01 1 OK"), reply
        dev = sim.device
        step = 10.0 / sim.profile.microstep_mm
        raw_over = []
        for i in range(args.moves):
            target = int(round(step * (1 + i % 2)))
            dist = abs(target - round(sim.true_position_mm() / sim.profile.microstep_mm))
            planned = move_time_s(dist, *dev.speed_accel_steps()) / args.time_scale
            t0 = time.perf_counter()
            _raw_move(raw, target)
            raw_over.append(time.perf_counter() - t0 - planned)
        raw.close()

        drv_t = []
        drv_over = []
        with ZaberStage(url, time_scale=args.time_scale) as stage:
            for _ in range(args.queries):
                t0 = time.perf_counter()
                stage.position_mm()
                drv_t.append(time.perf_counter() - t0)
            for i in range(args.moves):
                target_mm = 10.0 * (1 + i % 2)
                dist = abs(target_mm - sim.true_position_mm()) / sim.profile.microstep_mm
                planned = move_time_s(dist, *dev.speed_accel_steps()) / args.time_scale
                t0 = time.perf_counter()
                stage.move_to(target_mm)
                drv_over.append(time.perf_counter() - t0 - planned)

    raw_ms = statistics.median(raw_t) * 1e3
    drv_ms = statistics.median(drv_t) * 1e3
    raw_move_ms = statistics.median(raw_over) * 1e3
    drv_move_ms = statistics.median(drv_over) * 1e3
    print(f"query round trip (median of {args.queries}): raw pyserial {raw_ms:.3f} ms, driver {drv_ms:.3f} ms")
    print(f"move overhead beyond planned motion (median of {args.moves}, 10 mm moves, time scale "
          f"{args.time_scale:g}): raw poll loop {raw_move_ms:.1f} ms, driver move_to {drv_move_ms:.1f} ms")
    print(f"SUMMARY stage: query {drv_ms:.3f} ms vs raw {raw_ms:.3f} ms ({drv_ms / raw_ms:.2f}x); "
          f"move overhead {drv_move_ms:.1f} ms vs raw {raw_move_ms:.1f} ms "
          f"(+{drv_move_ms - raw_move_ms:.1f} ms)")
    return 0
