"""``mbrig stage``: drive a Zaber stage (real or simulated), or run the simulator."""

from __future__ import annotations

import argparse
import re
import signal
import sys
import threading

from mbrig.capture import zaber_flags as zf
from mbrig.capture.zaber import ZaberStage
from mbrig.capture.zaber_config import LinkConfig, ZaberConfig
from mbrig.capture.zaber_motion import fmt_mm
from mbrig.capture.zaber_nvstate import restore_on_port
from mbrig.capture.zaber_profile import A_LSQ600D, StageProfile
from mbrig.errors import UsageError
from mbrig.sim.zaber.simulator import FaultConfig, SimDeviceConfig, ZaberSimulator
from mbrig.tools import args as args_mod

__all__ = ["DESCRIPTION", "EPILOG", "register", "run"]

DESCRIPTION = (
    "Drive one axis of a Zaber ASCII stage over a serial port, a pty or socket://HOST:PORT, or run "
    "a simulated Zaber stage that speaks the same protocol. Moves are checked against the device "
    "limits and --soft-limits before anything is sent, and refused before homing unless "
    "--allow-unhomed. A fault (stall, limit, encoder, ...) prints one line and exits non-zero."
)
EPILOG = """\
examples:
  mbrig stage simulate --tcp 127.0.0.1:9550              # a simulated stage (Ctrl-C ends it)
  mbrig stage simulate --pty --faults stall --time-scale 10
  mbrig stage simulate --tcp 127.0.0.1:9550 --stdin-faults   # then type e.g. `stall` + Enter
  mbrig stage home --port socket://127.0.0.1:9550
  mbrig stage move 10 --port socket://127.0.0.1:9550
  mbrig stage pos --port socket://127.0.0.1:9550         # prints: 10.000 mm
  mbrig stage info --port /dev/ttyUSB0
  mbrig stage restore-settings --port /dev/ttyUSB0   # knob and checksum as they were before a crashed mbrig
  mbrig stage simulate --pty --lead-mm 25.4          # a stage of another lead (limit.max to match)
"""

_ACTIONS = ("info", "home", "move", "pos", "stop", "estop", "warnings", "restore-settings")
_FAULT_NAMES = ("stall, limit, encoder, voltage (FV), driver (FD), drop_reply, delay_reply, bad_checksum, garbage, "
                "disconnect, again (RJ AGAIN), not_a_number (NA)")
# `--soft-limits -5,700` (and `move -2`) must read as values, not as options: argparse takes
# only plain negative numbers for values unless told otherwise.
_NEGATIVE_VALUES = re.compile(r"^-\d+$|^-\d*\.\d+$|^-[\d.eE+-]*,[-\d.eE+]*$")


def _accept_negative_values(p: argparse.ArgumentParser) -> None:
    p._negative_number_matcher = _NEGATIVE_VALUES  # type: ignore[attr-defined]  # argparse's own hook


def _add_port_args(p: argparse.ArgumentParser) -> None:
    args_mod.add_port(p, required=True)
    p.add_argument("--device", type=int, default=1, help="device address on the chain (default 1)")
    p.add_argument("--axis", type=int, default=1, help="axis number (default 1)")
    p.add_argument("--allow-unhomed", action="store_true", help="allow moves before homing (careful)")
    args_mod.add_stage_config(p, rig_config_help="rig config (TOML/JSON) with [stage] microstep_mm and "
                                                 "soft_limits_mm; the flags above override it")
    args_mod.add_stage_profile(p)
    p.add_argument("--reply-timeout", type=float, default=0.5, help="seconds to wait for a reply (default 0.5)")
    p.add_argument("--time-scale", type=float, default=1.0,
                   help="the simulator's time scale, to shorten move timeouts (default 1)")


def register(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="stage_action", metavar="ACTION")
    sim = sub.add_parser("simulate", help="run a simulated Zaber stage until Ctrl-C",
                         description="Run a simulated Zaber A-LSQ600D on a pty or a TCP port. Prints "
                                     "`PTY /dev/pts/N` or `TCP HOST:PORT` on one line, then serves until "
                                     "Ctrl-C or SIGTERM.",
                         epilog="example:\n  mbrig stage simulate --tcp 127.0.0.1:9550 --faults stall\n",
                         formatter_class=argparse.RawDescriptionHelpFormatter)
    where = sim.add_mutually_exclusive_group(required=True)
    where.add_argument("--pty", action="store_true", help="serve on a new pseudo-terminal")
    where.add_argument("--tcp", metavar="HOST:PORT", help="serve on a TCP port (PORT 0: any free one)")
    sim.add_argument("--faults", default="", help="comma-separated faults armed at start: " + _FAULT_NAMES)
    sim.add_argument("--persistent", action="store_true", help="faults fire every time, not once")
    sim.add_argument("--time-scale", type=float, default=1.0, help="run motion X times faster than real time")
    sim.add_argument("--homed", action="store_true", help="start homed (default: needs `home`, like a real stage)")
    sim.add_argument("--start-mm", type=float, default=12.5, help="where the carriage is at power-on (mm)")
    sim.add_argument("--delay-s", type=float, default=1.0, help="delay_reply: seconds (default 1)")
    sim.add_argument("--firmware", type=int, choices=(6, 7), default=7,
                     help="answer firmware 7's setting names (device.id, ...) or firmware 6's (deviceid, ...)")
    sim.add_argument("--backlash-mm", type=float, default=0.0, help="model this much backlash (default 0)")
    sim.add_argument("--lead-mm", type=float, default=None,
                     help="a stage of this lead screw (mm/rev; limit.max follows, e.g. 25.4; default: the profile's)")
    sim.add_argument("--home-backoff-mm", type=float, default=0.0,
                     help="`home` ends this far from the sensor, moving away from it, as firmware 6 does (default 0)")
    sim.add_argument("--stdin-faults", action="store_true",
                     help="arm faults at run time: type fault names, `power_cycle`, a persistent flag (FV, FD, WV, WT) "
                          "or `clear` on stdin, one line each")
    sim.set_defaults(_stage_run=_simulate)

    helps = {"info": "identify the device and show limits, speed and flags", "home": "home the stage",
             "move": "move to MM (or by MM with --by)", "pos": "print the position in mm",
             "stop": "decelerate to a stop", "estop": "stop at once", "warnings": "show (or --clear) warning flags",
             "restore-settings": "put back the knob and checksum settings an mbrig that did not close cleanly changed"}
    for name in _ACTIONS:
        p = sub.add_parser(name, help=helps[name], description=helps[name].capitalize() + ".",
                           epilog=f"example:\n  mbrig stage {name}{' 10' if name == 'move' else ''} "
                                  "--port socket://127.0.0.1:9550\n",
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        if name == "move":
            p.add_argument("mm", type=args_mod.finite_mm, help="target position in mm")
            p.add_argument("--by", action="store_true", help="relative move")
            p.add_argument("--no-wait", action="store_true",
                           help="return once the move has started (then it goes straight, no one-sided approach)")
        if name == "home":
            p.add_argument("--timeout", type=float, help="seconds to wait (default: from travel and speed)")
        if name == "warnings":
            p.add_argument("--clear", action="store_true", help="clear the clearable flags")
        _add_port_args(p)
        _accept_negative_values(p)
        p.set_defaults(_stage_run=_drive)


def run(args: argparse.Namespace) -> int:
    fn = getattr(args, "_stage_run", None)
    if fn is None:
        raise UsageError(f"name an action: simulate, {', '.join(_ACTIONS)} (see `mbrig stage --help`)")
    return int(fn(args) or 0)


def _drive(args: argparse.Namespace) -> int:
    if args.stage_action == "restore-settings":
        return _restore_settings(args)
    with ZaberStage(args.port, _stage_config(args), time_scale=args.time_scale) as stage:
        _act(stage, args)
    return 0


def _stage_config(args: argparse.Namespace) -> ZaberConfig:
    """The flags of a stage action as the driver's config (``--no-wait``: straight to the target)."""
    profile = _profile(args)
    soft_limits_mm = args_mod.soft_limits(args, args_mod.rig_config(args))
    link = LinkConfig(device=args.device, reply_timeout_s=args.reply_timeout)
    return ZaberConfig(profile=profile, soft_limits_mm=soft_limits_mm, allow_unhomed=args.allow_unhomed, axis=args.axis,
                       approach_mm=0.0 if getattr(args, "no_wait", False) else args.approach_mm, link=link)


def _restore_settings(args: argparse.Namespace) -> int:
    """Put back the knob and checksum settings that mbrig's records say an mbrig changed."""

    args_mod.require_positive("--reply-timeout", args.reply_timeout)
    serial, done = restore_on_port(args.port, LinkConfig(device=args.device, reply_timeout_s=args.reply_timeout))
    print("restored " + ", ".join(done) if done else
          f"nothing to restore: no mbrig record of changed settings for serial {serial}")
    return 0


def _profile(args: argparse.Namespace) -> StageProfile | None:
    """The profile named by --profile and/or --microstep-mm (None: from the device ID), after the
    checks of the stage flags."""

    for flag, value in (("--reply-timeout", args.reply_timeout), ("--time-scale", args.time_scale)):
        args_mod.require_positive(flag, value)
    args_mod.approach_mm(args)
    return args_mod.stage_profile(args, args_mod.rig_config(args))


def _act(stage: ZaberStage, args: argparse.Namespace) -> None:
    action = args.stage_action
    if action == "info":
        _info(stage, args)
    elif action == "home":
        stage.home(timeout_s=args.timeout)
        print(f"homed: {stage.position_mm():.3f} mm")
    elif action == "move":
        if args.by:
            stage.move_by(args.mm, wait=not args.no_wait)
        else:
            stage.move_to(args.mm, wait=not args.no_wait)
        print(f"{fmt_mm(stage.position_mm())} mm")
    elif action == "pos":
        print(f"{stage.position_mm():.3f} mm")
        if not stage.homed:
            print(f"mbrig: note: the stage has no reference (WR): this position means nothing until "
                  f"`mbrig stage home --port {args.port}`", file=sys.stderr)
    elif action == "stop":
        stage.stop()
        print(f"stopped at {stage.position_mm():.3f} mm")
    elif action == "estop":
        stage.estop()
        print(f"emergency stop at {stage.position_mm():.3f} mm")
    elif action == "warnings":
        flags = stage.clear_warnings() if args.clear else stage.warnings()
        for f in sorted(flags, key=zf.flag_priority):
            print(f"{f}  {zf.describe(f)}: {zf.advice(f)}")
        if not flags:
            print("no warning flags")


def _info(stage: ZaberStage, args: argparse.Namespace) -> None:
    ident, lim = stage.identity, stage.limits
    print(f"port        {args.port}")
    print(f"device      {ident.name}: device id {ident.device_id} (`{ident.extra.get('id_setting', '?')}`)   "
          f"serial {ident.serial}   firmware {ident.firmware}")
    limit_max = int(ident.extra.get("limit.max", "0") or 0)
    print(f"profile     {stage.profile.name}, microstep {ident.microstep_mm * 1e3:.6f} um "
          f"(from {stage.profile.microstep_source})")
    print(f"limit.max   {limit_max} microsteps = {limit_max * ident.microstep_mm:.3f} mm "
          f"(the profile's travel: {stage.profile.travel_mm:g} mm)")
    print(f"limits      {lim.min_mm:.3f} .. {lim.max_mm:.3f} mm")
    approach = stage.approach_speed_mm_s()
    print(f"speed       {stage.maxspeed_mm_s():.3f} mm/s, accel {stage.accel_mm_s2():.1f} mm/s^2, homing "
          + ("?" if approach is None else f"{approach:.3f} mm/s (limit.approach.maxspeed)"))
    side = stage.approach
    print(f"approach    {side['side']}" + (f", overshoot {side['overshoot_mm']:g} mm" if side["overshoot_mm"] else ""))
    knob = ident.extra.get("knob.enable")
    print("knob        " + ("not reported" if knob is None else
                            f"{'on' if knob != '0' else 'off'} at open; off while mbrig holds the port"))
    print(f"position    {stage.position_mm():.3f} mm ({'homed' if stage.homed else 'NOT homed'})")
    triggered = stage.home_sensor_triggered()
    sensor = "" if triggered is None else f"; limit.home.triggered {int(triggered)}"
    print("reference   " + ("yes (no WR flag)" if stage.check_homed() else
                            f"NONE (WR): home it with `mbrig stage home --port {args.port}`") + sensor)
    print("flags       " + zf.format_flags(stage.warnings()))


def _simulate(args: argparse.Namespace) -> int:
    try:
        faults = FaultConfig.parse(args.faults, persistent=args.persistent, delay_s=args.delay_s)
        profile = A_LSQ600D if args.lead_mm is None else A_LSQ600D.with_lead(args.lead_mm)
        device = SimDeviceConfig(profile=profile, firmware=args.firmware, backlash_mm=args.backlash_mm,
                                 home_backoff_mm=args.home_backoff_mm)
        sim = ZaberSimulator(device, time_scale=args.time_scale, faults=faults, homed=args.homed,
                             initial_position_mm=args.start_mm)
    except ValueError as exc:
        raise UsageError(f"stage simulate: {exc}") from exc
    done = threading.Event()

    def _on_signal(signum: int, frame: object) -> None:
        done.set()

    old = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with sim:
            if args.pty:
                path = sim.start_pty()
                print(f"PTY {path}", flush=True)
            else:
                host, _, port = args.tcp.rpartition(":")
                try:
                    number = int(port)
                except ValueError as exc:
                    raise UsageError(f"--tcp {args.tcp!r}: give HOST:PORT, e.g. 127.0.0.1:9550") from exc
                if not 0 <= number <= 65535:
                    raise UsageError(f"--tcp {args.tcp}: port {number} is outside 0..65535 (0: any free port); "
                                     "e.g. 127.0.0.1:9550")
                try:
                    bound = sim.start_tcp(host or "127.0.0.1", number)
                except ValueError as exc:
                    raise UsageError(f"--tcp {args.tcp!r}: give HOST:PORT, e.g. 127.0.0.1:9550") from exc
                except OSError as exc:
                    raise UsageError(f"--tcp {args.tcp}: cannot listen there ({exc.strerror}); pick another port") from exc
                print(f"TCP {bound[0]}:{bound[1]}", flush=True)
            print(f"simulated {sim.profile.name}, firmware {args.firmware}, limit.max {sim.profile.travel_microsteps()} "
                  f"(time scale {args.time_scale:g}, "
                  f"faults: {args.faults or 'none'}); "
                  "Ctrl-C ends it", file=sys.stderr, flush=True)
            if args.stdin_faults:
                print(f"type a fault name and Enter to arm it ({_FAULT_NAMES}), `power_cycle`, a flag that stays "
                      "(FV, FD, WV, WT), or `clear` (disarms all, clears the flags)", file=sys.stderr, flush=True)
                threading.Thread(target=_read_faults, args=(sim, args.persistent), name="stage-sim-faults",
                                 daemon=True).start()
            while not done.wait(0.5):
                pass
    finally:
        for s, handler in old.items():
            signal.signal(s, handler)
    return 0


def _read_faults(sim: ZaberSimulator, persistent: bool) -> None:
    """Arm the faults named on stdin while the simulator runs (until end of input)."""
    for line in sys.stdin:
        for name in line.replace(",", " ").split():
            if name == "clear":
                sim.clear_faults()
                print("faults cleared", file=sys.stderr, flush=True)
                continue
            if name == "power_cycle":
                sim.power_cycle()
                print("power cycled: position lost, WR set", file=sys.stderr, flush=True)
                continue
            if name in ("FV", "FD", "WV", "WT"):
                sim.set_condition(name)
                print(f"{name} set (stays until `clear`)", file=sys.stderr, flush=True)
                continue
            try:
                sim.inject(name, persistent=persistent)
            except ValueError as exc:
                print(f"mbrig: {exc}", file=sys.stderr, flush=True)
            else:
                print(f"armed {name}" + (" (every time)" if persistent else " (once)"), file=sys.stderr, flush=True)
