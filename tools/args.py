"""Command-line options shared by several ``mbrig`` subcommands, and their parsers.

One place for the flags that mean the same in ``mbrig stage``, ``mbrig capture``,
``mbrig calibrate`` and ``mbrig rectify`` (the stage port, soft limits, microstep and rig
config; the camera settings; the board spec; worker threads; stage positions; HxW image sizes), so that their
help, their defaults and the messages about a bad value read the same everywhere.

``add_*`` add the options to a parser or argument group; the other functions turn the parsed
values into what the packages take, raising :class:`~mbrig.errors.UsageError` for a bad one.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from typing import Any

from tqdm import tqdm

from mbrig.capture.camera import CameraSettings
from mbrig.capture.opencv_camera import default_fourcc
from mbrig.capture.rig_toml import RigToml, load_rig_toml, parse_soft_limits
from mbrig.capture.zaber_profile import A_LSQ600D, StageProfile, profile_by_name
from mbrig.errors import UsageError
from mbrig.imagesize import ImageSize

__all__ = [
    "add_port",
    "port_arg",
    "add_stage_config",
    "add_stage_profile",
    "add_camera_options",
    "add_board",
    "add_workers",
    "rig_config",
    "soft_limits",
    "microstep_mm",
    "stage_profile",
    "approach_mm",
    "camera_settings",
    "check_workers",
    "add_progress",
    "show_progress",
    "progress_bar",
    "MAX_FRAME_PX",
    "require_positive",
    "parse_positions_list",
    "image_size_arg",
    "parse_size",
]

log = logging.getLogger(__name__)

#: the largest frame side a capture asks the camera for (px)
MAX_FRAME_PX = 16384

PORT_HELP = "serial device, pty path or socket://HOST:PORT"
SOFT_LIMITS_HELP = "the rig's soft limits in mm, e.g. 0,20"


def add_port(p: Any, *, required: bool = False, help: str = PORT_HELP) -> None:
    """``--port``: where the Zaber stage is (a ``socket://HOST:PORT`` URL's port checked: 1..65535)."""
    p.add_argument("--port", required=required, help=help, type=port_arg)


def port_arg(text: str) -> str:
    """``type=`` for ``--port``: the text as given; a ``socket://HOST:PORT`` whose PORT is not a
    number in 1..65535 is an argparse error (one line naming the option)."""
    if text.startswith("socket://"):
        _, _, port = text[len("socket://"):].partition("/")[0].rpartition(":")
        if not port.isdigit() or not 1 <= int(port) <= 65535:
            raise argparse.ArgumentTypeError(f"{text!r}: give socket://HOST:PORT with PORT 1..65535, "
                                             "e.g. socket://127.0.0.1:9550")
    return text


def add_stage_config(p: Any, *, soft_limits_help: str = SOFT_LIMITS_HELP,
                     microstep_help: str = "override the profile's microstep size (mm)",
                     rig_config_help: str = "rig config (TOML/JSON) with [stage] microstep_mm and soft_limits_mm; "
                                            "the flags override it") -> None:
    """``--soft-limits LO,HI``, ``--microstep-mm`` and ``--rig-config FILE`` (see :func:`soft_limits`
    and :func:`microstep_mm`)."""
    p.add_argument("--soft-limits", metavar="LO,HI", help=soft_limits_help)
    p.add_argument("--microstep-mm", type=float, help=microstep_help)
    p.add_argument("--rig-config", metavar="FILE", help=rig_config_help)


PROFILE_HELP = "stage profile (A-LSQ600D): use it even if the device ID does not match"
APPROACH_HELP = ("one-sided approach: overshoot by this much, then come back down (default: the profile's; "
                 "0: straight to the target)")


def add_stage_profile(p: Any, *, profile_help: str = PROFILE_HELP, approach_help: str = APPROACH_HELP) -> None:
    """``--profile NAME`` and ``--approach-mm MM`` (see :func:`stage_profile` and :func:`approach_mm`),
    as ``mbrig stage`` takes them."""
    p.add_argument("--profile", help=profile_help)
    p.add_argument("--approach-mm", type=float, default=None, metavar="MM", help=approach_help)


def add_camera_options(p: Any) -> None:
    """The webcam settings of a capture (read by :func:`camera_settings`)."""
    p.add_argument("--width", type=int, default=None, help="frame width (default 1280 real, 640 sim)")
    p.add_argument("--height", type=int, default=None, help="frame height (default 720 real, 480 sim)")
    p.add_argument("--fourcc", default=None, help="pixel format: MJPG (720p and above) or YUYV")
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--exposure", type=float, default=156.0, help="V4L2 exposure (100 us units); LifeCam values are snapped")
    p.add_argument("--auto-exposure", action="store_true", help="leave auto exposure on (not recommended)")
    p.add_argument("--white-balance", type=int, default=4500, metavar="K", help="fixed white balance temperature")
    p.add_argument("--focus", type=int, default=0, help="fixed focus (autofocus off)")
    p.add_argument("--strict", action="store_true", help="a camera setting that does not read back as asked is an error")
    p.add_argument("--any-exposure", action="store_true",
                   help="the camera takes any exposure (not a LifeCam): do not snap to 5, 10, 20, 39, ... 20000")


def add_board(p: Any, help: str = "board spec (.toml/.json); default SESSION/board.toml") -> None:
    """``--board FILE``: the ChArUco board spec."""
    p.add_argument("--board", help=help)


def add_workers(p: Any, help: str = "threads (default: all cores)") -> None:
    """``--workers N`` (checked by :func:`check_workers`)."""
    p.add_argument("--workers", type=int, default=None, help=help)


def rig_config(args: argparse.Namespace) -> RigToml:
    """The ``--rig-config`` file's settings (empty without the flag)."""

    path = getattr(args, "rig_config", None)
    return load_rig_toml(path) if path else RigToml()


def soft_limits(args: argparse.Namespace, cfg: RigToml) -> tuple[float, float] | None:
    """``--soft-limits``, else the rig config's, else none."""

    return parse_soft_limits(getattr(args, "soft_limits", None)) or cfg.soft_limits_mm


def microstep_mm(args: argparse.Namespace, cfg: RigToml) -> float | None:
    """``--microstep-mm``, else the rig config's, else None (the profile's); it must be > 0."""
    value = args.microstep_mm if args.microstep_mm is not None else cfg.microstep_mm
    if value is not None and not value > 0:
        raise UsageError(f"--microstep-mm must be > 0, got {value}")
    return value


def stage_profile(args: argparse.Namespace, cfg: RigToml) -> StageProfile | None:
    """The profile named by ``--profile`` and/or ``--microstep-mm`` (or the rig config's microstep);
    None: the driver picks it from the device ID (and refuses an unknown one)."""

    ustep = microstep_mm(args, cfg)
    name = getattr(args, "profile", None)
    try:
        profile = profile_by_name(name) if name else None
    except KeyError as exc:
        raise UsageError(f"--profile: {exc.args[0]}") from None
    if ustep is not None:
        source = "--microstep-mm" if getattr(args, "microstep_mm", None) is not None else f"rig config {cfg.source}"
        profile = (profile or A_LSQ600D).with_microstep(ustep, source=source)
    return profile


def approach_mm(args: argparse.Namespace) -> float | None:
    """``--approach-mm``: None (the profile's overshoot) or 0..50 mm."""
    value = getattr(args, "approach_mm", None)
    if value is not None and not 0 <= value <= 50:
        raise UsageError(f"--approach-mm {value:g}: give 0..50 mm (0: straight to the target)")
    return value


def camera_settings(args: argparse.Namespace, *, sim: bool) -> CameraSettings:
    """The options of :func:`add_camera_options` as settings; the default size is 640x480 on
    the virtual rig (``sim``) and 1280x720 on the real one."""

    for flag, value in (("--width", args.width), ("--height", args.height)):
        if value is not None and not 0 < value <= MAX_FRAME_PX:
            raise UsageError(f"{flag} {value}: give a frame size in 1..{MAX_FRAME_PX} px "
                             f"(default {'640x480' if sim else '1280x720'})")
    if args.fourcc is not None and (len(args.fourcc) != 4 or not args.fourcc.isascii()):
        raise UsageError(f"--fourcc {args.fourcc}: a pixel format is four ASCII characters (MJPG, YUYV)")
    width = args.width or (640 if sim else 1280)
    height = args.height or (480 if sim else 720)
    return CameraSettings(
        width=width, height=height, fourcc=args.fourcc or default_fourcc(width, height), fps=args.fps,
        auto_exposure=args.auto_exposure, exposure=None if args.auto_exposure else args.exposure,
        white_balance_k=args.white_balance, focus=args.focus,
    )


def finite_mm(text: str) -> float:
    """``type=`` for a position in mm: a finite number (``nan``, ``inf`` and words refused by argparse)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of mm") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r}: give a finite number of mm")
    return value


def add_progress(p: Any) -> None:
    """``--no-progress``: no progress bar (bars show only when stderr is a terminal anyway)."""
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bar (a bar shows only on a terminal: logs and pipes get none)")


def show_progress(args: argparse.Namespace | None = None) -> bool:
    """Whether a command shows progress bars: stderr is a terminal and ``--no-progress`` was not
    given (``args`` None: the terminal alone decides). Every long command's bar goes through this."""
    if args is not None and getattr(args, "no_progress", False):
        return False
    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):  # replaced or closed
        return False


def progress_bar(args: argparse.Namespace | None, iterable: Any = None, **kw: Any) -> Any:
    """A tqdm bar on stderr that shows only where :func:`show_progress` says (else a silent one)."""

    kw.setdefault("leave", False)
    kw.setdefault("file", sys.stderr)
    return tqdm(iterable, disable=not show_progress(args), **kw)


def check_workers(args: argparse.Namespace) -> None:
    """``--workers`` is None (all cores) or >= 1."""
    n = getattr(args, "workers", None)
    if n is not None and n < 1:
        raise UsageError(f"--workers must be >= 1, got {n}")


def require_positive(flag: str, value: float) -> None:
    """``flag``'s ``value`` must be > 0."""
    if not value > 0:
        raise UsageError(f"{flag} must be > 0, got {value:g}")


def parse_positions_list(text: str | None, flag: str = "--positions") -> list[float] | None:
    """``"0,2,10"`` -> [0.0, 2.0, 10.0] mm (None: not given)."""
    if text is None:
        return None
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise UsageError(f"{flag} {text!r}: give millimetres separated by commas, e.g. 0,2,10") from None


def image_size_arg(text: str) -> ImageSize:
    """``type=`` for an ``HxW`` option (``--size 256x512``): :meth:`ImageSize.parse`, its mistake
    an argparse error (one line naming the option)."""
    try:
        return ImageSize.parse(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"size {text!r} must be HxW in px, e.g. 256x512") from None


def parse_size(text: str | None, flag: str = "--size") -> ImageSize | None:
    """An ``HxW`` option's value after parsing (None: not given); a mistake is a UsageError
    naming ``flag``."""
    if text is None:
        return None
    try:
        return ImageSize.parse(text)
    except ValueError:
        raise UsageError(f"{flag} {text!r}: give HxW in px, both sides > 0, e.g. {flag} 256x512") from None
