"""The ``mbrig`` command: one entry point, a subcommand per job.

Each subcommand has its line for ``mbrig --help`` in :data:`COMMANDS` and lives in a module
``mbrig.tools.cmd_<name>`` that defines

* ``DESCRIPTION`` and ``EPILOG`` (an example) for ``mbrig NAME --help``;
* ``register(parser)``: adds its arguments;
* ``run(args) -> int``: does the work (through the packages) and returns the exit code.

Only the module of the command being run is imported (:func:`build_parser`), so each may import
what it needs at its top.

A user's mistake or a device fault is an :class:`mbrig.MbrigError`: it is printed as one
line ``mbrig: error: ...`` with a non-zero exit; ``--debug`` shows the traceback. An error
about one setting carries its ``field`` (``near_m``); :func:`error_message` names the flag
instead (``--near-m``), through :data:`FIELD_FLAGS` for the fields whose flag is not simply
the field's name with dashes.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
from collections.abc import Sequence

from mbrig import __version__
from mbrig.errors import MbrigError
from mbrig.interrupt import install_quiet_interrupts

__all__ = ["main", "build_parser", "command_of", "COMMANDS", "OneLineParser", "FIELD_FLAGS", "flag_for", "error_message"]

log = logging.getLogger(__name__)

#: Each command and its line in `mbrig --help`, in the lab workflow's order.
COMMANDS: dict[str, str] = {
    "stage": "drive the Zaber stage (info, home, move, pos, stop) or run a simulated one",
    "sim": "virtual rig: write a scene (preset + seed), render one with exact depth, or a preset's occlusion statistics",
    "capture": "capture scenes (0, 2, 10 mm views) and calibration views into a session folder",
    "session": "verify or summarise a capture session folder (check, info)",
    "import": "import a multi-view capture (Middlebury layouts or three files) as a rectified set with disparity ground truth",
    "board": "ChArUco board: write a spec, render a printable board (PDF/PNG), test detection",
    "calibrate": "calibrate the camera (intrinsics + quality report) and the stage axis / true baselines",
    "rectify": "rectify a session's scenes into rectified/NNNN/{L,R1,R2}.png (or --check the rectification)",
    "train": "train the multi-baseline depth network (or a single-baseline baseline) on rectified sessions",
    "eval": "evaluate trained runs per depth range (the paper's Table I) and draw the qualitative figure",
    "predict": "predict disparity and metric depth of single images (a file, a folder or a camera)",
    "export": "export the inference graph (encoder + decoder 3) to ONNX or TorchScript",
    "bench": "run a benchmark (each prints its figures and one SUMMARY line)",
    "demo": "run the whole lab workflow on the virtual rig (capture, calibrate, rectify, train, evaluate) with a report",
}

EXAMPLES = """\
examples:
  mbrig stage simulate --tcp 127.0.0.1:9550          # a simulated Zaber stage
  mbrig stage home --port socket://127.0.0.1:9550
  mbrig stage move 10 --port socket://127.0.0.1:9550
  mbrig CMD --help                                   # what CMD does, with an example
"""


#: Library fields whose command-line flag is not ``--`` + the field with dashes for underscores.
FIELD_FLAGS: dict[str, str] = {
    "positions_mm": "--positions",
    "flush_frames": "--flush",
    "average_frames": "--average",
    "pause_s": "--pause",
    "batch_size": "--batch",
    "checkpoint_every_steps": "--checkpoint-every",
    "log_every_steps": "--log-every",
    "fx_px": "--focal-px",
}


def flag_for(field: str) -> str:
    """The command-line flag of a library field: ``near_m`` -> ``--near-m``."""
    return FIELD_FLAGS.get(field, "--" + field.replace("_", "-"))


def error_message(exc: MbrigError) -> str:
    """The one line the command line prints for ``exc``: a message about a field names its flag.

    A message that starts with the field (``near_m 0: ...``, or ``rig config F: ...`` for
    ``rig_config``) gets the flag in its place (``--near-m 0: ...``); any other message about a
    field is prefixed with it (``--near-m: ...``)."""
    text = str(exc)
    field = getattr(exc, "field", None)
    if not field:
        return text
    flag = flag_for(field)
    for name in (field, field.replace("_", " ")):
        if text.startswith(name) and text[len(name):len(name) + 1] in ("", " ", ":"):
            return flag + text[len(name):]
    return f"{flag}: {text}"


class OneLineParser(argparse.ArgumentParser):
    """An argument mistake is one line naming the command and where its help is (no usage dump).

    Subparsers (``mbrig train``, ``mbrig stage move``, ...) inherit the class."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see `{self.prog} --help`)\n")


def _load(name: str):
    return importlib.import_module(f"mbrig.tools.cmd_{name}")


def command_of(argv: Sequence[str]) -> str | None:
    """The command that ``argv`` runs: its first word that is not an option (the top-level options
    take no value), or None."""
    return next((word for word in argv if not word.startswith("-")), None)


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``mbrig`` parser. Every command is listed with its help line; only ``command``'s module
    is imported and adds its arguments (``"all"``: every command's), so `mbrig --help` imports no
    command and a command loads only what it uses."""
    parser = OneLineParser(
        prog="mbrig",
        description=(
            "mbrig drives a multi-baseline depth rig (a webcam on a Zaber linear stage), "
            "captures and calibrates three-view sets, rectifies them and trains the "
            "multi-baseline monocular depth network on them. Every command also runs on "
            "the virtual rig (a simulated stage and a rendering camera)."
        ),
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"mbrig {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks and debug logging")
    parser.add_argument("-v", "--verbose", action="store_true", help="info logging")
    sub = parser.add_subparsers(dest="command", metavar="CMD")
    for name, help_line in COMMANDS.items():
        if command not in (name, "all"):
            sub.add_parser(name, help=help_line)
            continue
        mod = _load(name)
        p = sub.add_parser(
            name,
            help=help_line,
            description=getattr(mod, "DESCRIPTION", help_line),
            epilog=getattr(mod, "EPILOG", None),
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        mod.register(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    as_program = argv is None  # run as `mbrig ...`, not called by a test in its own process
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    if as_program and not debug:

        install_quiet_interrupts()
    if not debug:  # OpenCV's own [ WARN ] lines (e.g. a camera that does not open) would hide mbrig's one line
        os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")
    parser = build_parser(command_of(argv))
    args = parser.parse_args(argv)
    level = logging.DEBUG if args.debug else (logging.INFO if args.verbose else logging.WARNING)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except MbrigError as exc:
        if debug:
            raise
        print(f"mbrig: error: {error_message(exc)}", file=sys.stderr)
        return exc.exit_code
    except BrokenPipeError:  # the output was piped into a reader that quit (`| head`): not an error to report
        try:  # keep Python's exit-time flush from failing on the closed pipe
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except (OSError, ValueError):
            pass
        return 141
    except OSError as exc:  # an output folder that cannot be written (permissions, full disk, not a folder, ...)
        if debug:
            raise
        where = f" ({exc.filename})" if exc.filename else ""
        print(f"mbrig: error: {exc.strerror or exc}{where}: check the path, its permissions and the free space "
              "(--debug shows where)", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        if debug:
            raise
        print("mbrig: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
