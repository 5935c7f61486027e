"""``mbrig capture``: capture scenes and calibration views into a session folder."""

from __future__ import annotations

import argparse
import contextlib
import logging
import re
import shlex
import signal
import sys
import time
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, Any

from mbrig.calibrate.pipeline import session_board
from mbrig.capture.engine import CaptureInterrupted, CaptureRun
from mbrig.capture.errors import CameraError
from mbrig.capture.opened_rig import RealRigConfig, open_real_rig
from mbrig.capture.pipeline import capture_intrinsics, capture_scenes, capture_stage
from mbrig.capture.plan import CapturePlan, parse_positions
from mbrig.capture.rig_toml import RigToml
from mbrig.capture.zaber_config import ZaberConfig
from mbrig.errors import MbrigError, UsageError
from mbrig.formats.board import DEFAULT_BOARD, load_board_spec
from mbrig.formats.session import SessionFolder
from mbrig.interrupt import note_interrupt
from mbrig.sim.scene.model import Realism
from mbrig.sim.virtual_rig import SimRigConfig, open_sim_rig
from mbrig.tools import args as args_mod

if TYPE_CHECKING:
    from mbrig.capture.engine import CaptureEngine, SceneResult
    from mbrig.capture.opened_rig import OpenedRig
    from mbrig.capture.plan import CapturePlan
    from mbrig.formats.board import BoardSpec
    from mbrig.formats.session import SessionFolder

__all__ = ["DESCRIPTION", "EPILOG", "register", "run"]

log = logging.getLogger(__name__)

DESCRIPTION = (
    "For each scene the stage moves to every position of the plan, waits until IDLE, settles, "
    "flushes the camera's stale frames and grabs (averaging N frames). Each image is written to a "
    "temporary file, fsynced and renamed; a scene enters journal.jsonl only when all its views are "
    "on disk. Ctrl-C (or a stage or camera error) stops the stage, discards the unfinished scene "
    "and says how to resume; --resume continues after the last journaled scene. "
    "`scenes` without --count is the lab mode: arrange the objects, Enter captures, r redoes the "
    "last scene, q quits. `intrinsics` keeps frames of a hand-held ChArUco board with enough "
    "corners; `stage` takes a fixed board at many stage positions. --rig sim runs any of them on "
    "the virtual rig (the Zaber simulator on a pty and the rendering camera)."
)
EPILOG = """\
examples:
  mbrig capture scenes --rig sim --preset small-objects --seed 1 --count 5 --out /tmp/S --time-scale 20
  mbrig capture scenes --port /dev/ttyUSB0 --camera 0 --out lab-2026-12-13            # lab mode
  mbrig capture scenes --port /dev/ttyUSB0 --camera 0 --out lab-2026-12-13 --count 200 --pause 5 --resume
  mbrig capture intrinsics --port /dev/ttyUSB0 --camera 0 --board board.toml --out lab-2026-12-13 --count 25
  mbrig capture stage --port /dev/ttyUSB0 --camera 0 --board board.toml --out lab-2026-12-13 --positions 0:10:1
"""


def _common(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("rig")
    g.add_argument("--out", required=True, metavar="SESSION", help="session folder (created if missing)")
    g.add_argument("--resume", action="store_true", help="continue a session after the last journaled capture")
    g.add_argument("--rig", choices=("real", "sim"), default=None,
                   help="real hardware or the virtual rig (default: what SESSION/session.json records, else real)")
    args_mod.add_port(g, help="stage port: /dev/ttyUSB0, a pty path or socket://HOST:PORT (real rig)")
    g.add_argument("--camera", default="0", help="camera index, /dev/videoN, a video file or an image pattern (default 0)")
    g.add_argument("--backend", default="auto", help="OpenCV backend: auto (V4L2 on Linux), any, v4l2, dshow, msmf, ...")
    g.add_argument("--home", action="store_true",
                   help="home the stage before capturing; without it a stage with no reference (WR) is refused "
                        "at the start (the virtual rig always homes)")
    args_mod.add_stage_config(g, soft_limits_help="the rig's soft limits in mm, e.g. 0,20: a position outside is refused",
                              microstep_help="override the stage profile's microstep size in mm (real rig)",
                              rig_config_help="rig config (TOML/JSON): [stage] microstep_mm, soft_limits_mm")
    args_mod.add_stage_profile(g, profile_help="stage profile (A-LSQ600D): use it even if the device ID does not match "
                                               "(default: from the device ID; an unknown device is refused)",
                               approach_help="one-sided approach against backlash: every position is approached from "
                                             "above, overshooting by MM (default: the profile's, 0.5 mm for the "
                                             "A-LSQ600D; 0: straight to each target); recorded in meta.json")
    g = p.add_argument_group("camera")
    args_mod.add_camera_options(g)
    g = p.add_argument_group("timing")
    g.add_argument("--settle-ms", type=float, default=300.0, help="wait after IDLE before grabbing (default 300)")
    g.add_argument("--flush", type=int, default=None, metavar="N", help="frames discarded after a move (default buffer+2)")
    g.add_argument("--average", type=int, default=1, metavar="N", help="frames averaged into each view (default 1)")
    g = p.add_argument_group("virtual rig (--rig sim)")
    g.add_argument("--preset", default=None, help="scene preset (small-objects, street; default: the session's, else "
                                                 "small-objects)")
    g.add_argument("--seed", type=int, default=None, help="seed of the scene randomiser (default: the session's, else 0)")
    g.add_argument("--time-scale", type=float, default=1.0, help="simulated stage speed-up (tests use 20+)")
    g.add_argument("--faults", default="", help="simulator faults to arm, e.g. stall,limit")
    g.add_argument("--clean", action="store_true", help="exact renders: no noise, vignetting, JPEG or supersampling")
    args_mod.add_progress(p)


def register(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="capture_mode", metavar="MODE")
    p = sub.add_parser("scenes", help="capture scenes: the views at every position of the plan",
                       description="Capture scenes into SESSION/scenes/NNNN/pos{k}.png (k = index into --positions).",
                       epilog="example:\n  mbrig capture scenes --rig sim --count 5 --out /tmp/S --time-scale 20\n",
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    _common(p)
    p.add_argument("--positions", default="0,2,10", help="stage positions in mm (default 0,2,10)")
    p.add_argument("--count", type=int, default=None,
                   help="scenes the session should hold (a resumed run captures the rest); without it, the lab mode")
    p.add_argument("--pause", type=float, default=0.0, metavar="S", help="pause between scenes with --count (seconds)")
    p.add_argument("--serpentine", action="store_true", help="visit 0,2,10 then 10,2,0 (files keep their roles)")
    p = sub.add_parser("intrinsics", help="keep frames of a ChArUco board moved by hand",
                       description="Keep frames with enough ChArUco corners into SESSION/calib/intrinsics/.",
                       epilog="example:\n  mbrig capture intrinsics --rig sim --count 15 --out /tmp/S\n",
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    _common(p)
    p.add_argument("--board", help="board spec (TOML/JSON); default: the board session.json records, else on the "
                                   "virtual rig its own board")
    p.add_argument("--count", type=int, default=20, help="frames the session should hold (default 20)")
    p.add_argument("--min-corners", type=int, default=12, help="corners a frame needs (default 12)")
    p = sub.add_parser("stage", help="a fixed board at many stage positions (stage-axis calibration)",
                       description="Capture SESSION/calib/stage/NNNN/pos{k}.png at every position of --positions.",
                       epilog="example:\n  mbrig capture stage --rig sim --positions 0:10:1 --out /tmp/S\n",
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    _common(p)
    p.add_argument("--board", help="board spec (TOML/JSON); recorded in session.json (default: the board it records)")
    p.add_argument("--positions", default="0:10:1", help="stage positions in mm (default 0:10:1)")
    p.add_argument("--poses", type=int, default=1,
                   help="board poses the session should hold; the board is moved between them (default 1)")


def _command_line() -> list[str] | None:
    """This command's arguments from ``capture`` on, when it was started from a shell."""
    argv = sys.argv[1:]
    return argv[argv.index("capture"):] if "capture" in argv else None


def _command_text() -> str:
    argv = _command_line()
    return "mbrig " + " ".join(shlex.quote(a) for a in argv) if argv else ""


def _without_faults(argv: list[str]) -> list[str]:
    """``argv`` without ``--faults X`` / ``--faults=X`` (a resume must not arm the fault again)."""
    out: list[str] = []
    skip = False
    for a in argv:
        if skip:
            skip = False
        elif a == "--faults":
            skip = True
        elif not a.startswith("--faults="):
            out.append(a)
    return out


def _resume_hint(args: argparse.Namespace) -> str:
    argv = _command_line()
    if argv:
        if "--resume" not in argv:
            argv = argv + ["--resume"]
        return "run: mbrig " + " ".join(shlex.quote(a) for a in _without_faults(argv))
    return f"run the same `mbrig capture {args.capture_mode} ... --out {args.out}` with --resume"


def _run(args: argparse.Namespace) -> CaptureRun:
    """``--resume``, the command line session.json records, and what an interruption's message ends with."""
    return CaptureRun(resume=args.resume, command=_command_text(), resume_hint=_resume_hint(args))


#: The stage driver's advice for a real stage (what to fix, then home it), which on the virtual rig
#: does not apply: its faults are simulated, and it homes its stage itself at every start.
_HOME_ADVICE = re.compile(r"; [^;]*?home the stage( again)? \(`mbrig stage home --port [^`]*`\)")


def _sim_message(exc: MbrigError, faults: str) -> MbrigError:
    """A stage fault's message as it fits ``--rig sim``: the fault was simulated (``--faults``),
    and the virtual rig homes its simulated stage when a capture starts, so neither the driver's
    advice nor its `mbrig stage home --port ...` applies (the resume hint drops --faults)."""
    why = f"the simulated fault that --faults {faults} armed" if faults else "a simulated fault"
    text = _HOME_ADVICE.sub(f"; on the virtual rig this is {why}: nothing to fix (the simulated stage is homed "
                            "again when the capture restarts)", str(exc), count=1)
    if text != str(exc):
        exc.args = (text,)
    return exc


def _rig_defaults(args: argparse.Namespace, folder: SessionFolder) -> None:
    """``--rig``, ``--preset`` and ``--seed`` not given: what the session's session.json records
    (a session captured on the virtual rig goes on on it), else the real rig, small-objects, 0."""
    rig: dict[str, Any] = {}
    if folder.path.is_dir() and folder.exists():
        recorded = folder.session_info.get("rig")
        rig = recorded if isinstance(recorded, dict) else {}
    if args.rig is None:
        args.rig = "sim" if rig.get("kind") == "sim" else "real"
        if rig.get("kind") == "sim":
            print(f"mbrig: note: --rig sim (as {folder.session_json} records)", file=sys.stderr)
    same = args.rig == "sim" and rig.get("kind") == "sim"
    if args.preset is None:
        args.preset = rig.get("preset") if same and isinstance(rig.get("preset"), str) else "small-objects"
    if args.seed is None:
        seed = rig.get("seed") if same else None
        args.seed = seed if isinstance(seed, int) and not isinstance(seed, bool) else 0


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """SIGTERM (kill) ends a capture like Ctrl-C: stage stopped, unfinished scene discarded."""
    def handler(signum: int, frame: Any) -> None:
        note_interrupt()
        raise KeyboardInterrupt

    try:
        old = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def _board(args: argparse.Namespace) -> BoardSpec:
    """``--board``, else the board the session's earlier captures recorded (session.json), else on
    the virtual rig its own board (the real rig's intrinsics need the printed board's spec)."""

    if getattr(args, "board", None):
        return load_board_spec(args.board)
    recorded = session_board(args.out)
    if recorded is not None:
        return recorded
    if args.rig == "real" and args.capture_mode == "intrinsics":
        raise UsageError("--board FILE is needed on the real rig (the spec of the printed board; `mbrig board spec` writes one)")
    return DEFAULT_BOARD


@contextlib.contextmanager
def _open_rig(args: argparse.Namespace, board: Any = None) -> Iterator[OpenedRig]:
    settings = args_mod.camera_settings(args, sim=args.rig == "sim")
    rig_cfg = args_mod.rig_config(args)  # read once: soft limits (both rigs) and microstep (real rig)
    approach_mm = args_mod.approach_mm(args)  # the same one-sided approach on both rigs
    if args.rig == "sim":
        if args.time_scale <= 0:
            raise UsageError(f"--time-scale must be > 0, got {args.time_scale}")
        if args.port:  # the virtual camera must ride the stage it renders from: the rig runs its own
            print(f"mbrig: warning: --port {args.port} is not used with --rig sim (the virtual rig runs its own "
                  "simulated stage on a pty); drop --rig sim to drive that port", file=sys.stderr)
        if args.microstep_mm is not None:
            raise UsageError("--microstep-mm is for the real rig: the virtual stage has the A-LSQ600D profile's microstep")
        # a rig config's microstep describes the real stage: the virtual one keeps the exact profile
        realism = None
        if args.clean:

            realism = Realism.clean(supersampling=1)
        cfg = SimRigConfig(preset=args.preset, seed=args.seed, width=settings.width, height=settings.height,
                           time_scale=args.time_scale, faults=args.faults, board=board, realism=realism,
                           stage=ZaberConfig(soft_limits_mm=args_mod.soft_limits(args, rig_cfg), approach_mm=approach_mm,
                                             profile=args_mod.stage_profile(args, RigToml())))  # --profile only: no microstep
        with open_sim_rig(cfg, settings, strict=args.strict) as rig:
            _report_camera(rig.camera_record)
            yield rig
    else:
        if not args.port and args.capture_mode != "intrinsics":  # the board moves by hand: no stage needed
            raise UsageError("--port is needed on the real rig (e.g. /dev/ttyUSB0), or use --rig sim")
        soft = args_mod.soft_limits(args, rig_cfg)
        profile = args_mod.stage_profile(args, rig_cfg)
        stage = ZaberConfig(soft_limits_mm=soft, approach_mm=approach_mm, profile=profile) if args.port else ZaberConfig()
        cfg_real = RealRigConfig(port=args.port, camera_source=args.camera, backend=args.backend,
                                 exposure_steps=() if args.any_exposure else None, stage=stage)
        with open_real_rig(cfg_real, settings, strict=args.strict, home=args.home,
                           require_homed=args.capture_mode != "intrinsics") as rig:
            _report_camera(rig.camera_record)
            yield rig


def _report_camera(record: dict[str, Any]) -> None:
    """Say each camera warning and note once (the drivers only record them, and log at INFO)."""
    for w in record.get("warnings", []):
        print(f"mbrig: warning: camera: {w}", file=sys.stderr)
    for n in record.get("notes", []):
        print(f"mbrig: note: camera: {n}", file=sys.stderr)


def run(args: argparse.Namespace) -> int:
    mode = getattr(args, "capture_mode", None)
    if mode is None:
        raise UsageError("name a mode: mbrig capture scenes | intrinsics | stage (see mbrig capture --help)")

    folder = SessionFolder(args.out)
    folder.writes_inside()  # before the first byte: no symbolic link out of the session
    _rig_defaults(args, folder)
    if args.resume:
        folder.require_ok("resume it")  # a journal that `session check` calls NOT OK is not added to
    try:
        with _sigterm_as_interrupt(), folder.lock():
            if mode == "scenes":
                return _run_scenes(args, folder)
            return _run_calib(args, folder, mode)
    except MbrigError as exc:
        raise _sim_message(exc, args.faults) if args.rig == "sim" else _real_message(exc)


def _real_message(exc: MbrigError) -> MbrigError:
    """A camera that does not open on the real rig: say that ``--rig sim`` is the virtual rig (a
    simulated stage from `mbrig stage simulate` has no camera riding it)."""

    if isinstance(exc, CameraError) and "cannot be opened" in str(exc):
        exc.args = (f"{exc}; no webcam here? `--rig sim` runs the capture on the virtual rig (its own simulated "
                    "stage and rendering camera; a `mbrig stage simulate` port has no camera)",)
    return exc


def _plan(args: argparse.Namespace, positions: str, count: int | None) -> CapturePlan:
    return CapturePlan(positions_mm=parse_positions(positions), serpentine=getattr(args, "serpentine", False),
                       settle_s=args.settle_ms / 1000.0, flush_frames=args.flush, average_frames=args.average,
                       count=count, pause_s=getattr(args, "pause", 0.0))


def _scene_progress(args: argparse.Namespace, bars: list[Any]) -> Callable[[SceneResult], None]:
    """After each scene of ``--count N``: the bar on a terminal, else one line per scene (a log
    shows progress too); nothing with --no-progress."""
    def after(r: SceneResult) -> None:
        if bars and not bars[0].disable:
            bars[0].update(1)
        elif not args.no_progress:
            held = r.id + 1
            print(f"scene {r.id:04d}: {len(r.views)} views in {r.duration_s:.2f} s ({held} of {args.count})",
                  file=sys.stderr, flush=True)
    return after


def _run_scenes(args: argparse.Namespace, folder: SessionFolder) -> int:
    plan = _plan(args, args.positions, args.count)
    bars: list[Any] = []

    def start(first: int, left: int) -> None:
        if left == 0:
            print(f"{folder.path} already holds {first} of {args.count} scenes: nothing left to capture")
        bars.append(args_mod.progress_bar(args, total=args.count, initial=first, unit="scene", desc="capture",
                                          dynamic_ncols=True, leave=True))

    t0 = time.monotonic()
    with _open_rig(args) as rig:
        try:  # --count is the session's total: a resumed run captures what is left of it
            outcome = capture_scenes(rig, folder, plan, total=args.count, run=_run(args), on_start=start,
                                     after_scene=_scene_progress(args, bars),
                                     interactive=lambda engine, first: _lab_mode(engine, first, rig))
        finally:
            for bar in bars:
                bar.close()
    dt = time.monotonic() - t0
    results = outcome.results
    ids = [r.id for r in results]
    per = sum(r.duration_s for r in results) / len(results) if results else 0.0
    print(f"captured {len(results)} scenes" + (f" ({ids[0]:04d}..{ids[-1]:04d})" if ids else "")
          + f" in {dt:.1f} s ({per:.2f} s per scene); {folder.path} holds {len(folder.completed_scenes())} scenes")
    print(f"verify with: mbrig session check {folder.path}")
    return 0


def _lab_mode(engine: CaptureEngine, first: int, rig: OpenedRig) -> list[SceneResult]:
    """Enter captures the next scene, r redoes the last one, q (or end of input) quits."""

    results: list[SceneResult] = []
    try:
        return _lab_loop(engine, first, rig, results)
    except KeyboardInterrupt:  # Ctrl-C at the prompt: no scene is open
        raise CaptureInterrupted(
            f"interrupted at the prompt: {len(results)} scenes captured in this run; to continue, {engine.resume_hint}"
        ) from None


def _lab_loop(engine: CaptureEngine, first: int, rig: OpenedRig, results: list[SceneResult]) -> list[SceneResult]:
    scene = first
    while True:
        prompt = f"scene {scene:04d}: arrange the objects, then Enter to capture (r: redo last, q: quit)> "
        print(prompt, end="", file=sys.stderr, flush=True)
        line = sys.stdin.readline()
        if not line or line.strip().lower() in ("q", "quit"):
            print("", file=sys.stderr)
            return results
        cmd = line.strip().lower()
        if cmd == "r":
            if not results:
                print("nothing to redo in this run", file=sys.stderr)
                continue
            last = results.pop()
            engine.discard("scene", last.id)
            scene = last.id
            print(f"scene {scene:04d} discarded; capturing it again", file=sys.stderr)
        elif cmd:
            print(f"unknown input {cmd!r}: Enter captures, r redoes the last scene, q quits", file=sys.stderr)
            continue
        extra = rig.before_scene(scene) if rig.before_scene is not None else {}
        result = engine.capture_scene(scene, extra or {})
        results.append(result)
        print(f"scene {scene:04d} captured in {result.duration_s:.2f} s", file=sys.stderr)
        scene += 1


def _run_calib(args: argparse.Namespace, folder: SessionFolder, mode: str) -> int:
    total = ("--count", args.count) if mode == "intrinsics" else ("--poses", args.poses)
    if total[1] < 1:  # the session's total; 0 would "capture" nothing and exit 0
        raise UsageError(f"{total[0]} must be >= 1, got {total[1]}")
    board = _board(args)
    positions = args.positions if mode == "stage" else "0"
    plan = _plan(args, positions, None)
    with _open_rig(args, board) as rig:
        if mode == "intrinsics":
            return _run_intrinsics(args, folder, rig, board, plan)
        return _run_stage(args, folder, rig, board, plan)


def _run_intrinsics(args: argparse.Namespace, folder: SessionFolder, rig: OpenedRig, board: BoardSpec,
                    plan: CapturePlan) -> int:
    out = capture_intrinsics(rig, folder, board, plan, total=args.count, min_corners=args.min_corners, run=_run(args),
                             on_frame=lambda text, c: print(text, file=sys.stderr))
    if out.nothing_left:  # --count is the session's total
        print(f"{folder.path} already holds {out.have} intrinsics captures (asked for {out.total}): nothing left to capture")
        return 0
    print(f"kept {len(out.kept)} intrinsics frames from {out.tried} looked at; coverage {out.coverage.bar()}")
    print(f"{folder.path} holds {len(folder.completed('intrinsics'))} intrinsics frames")
    return 0


def _run_stage(args: argparse.Namespace, folder: SessionFolder, rig: OpenedRig, board: BoardSpec,
               plan: CapturePlan) -> int:
    def between(i: int) -> None:
        if rig.before_calib is None:
            print(f"pose {i:04d}: move the board to a new pose, then Enter", end="", file=sys.stderr, flush=True)
            if not sys.stdin.readline():
                raise KeyboardInterrupt

    out = capture_stage(rig, folder, board, plan, total=args.poses, run=_run(args), between_poses=between,
                        after_pose=lambda r: print(f"pose {r.id:04d}: {len(r.views)} views in {r.duration_s:.1f} s",
                                                   file=sys.stderr))
    if out.nothing_left:  # --poses is the session's total
        print(f"{folder.path} already holds {out.have} stage captures (asked for {out.total}): nothing left to capture")
        return 0
    print(f"captured {len(out.results)} stage-calibration poses at {len(plan.positions_mm)} positions; "
          f"{folder.path} holds {len(folder.stage_captures())}")
    return 0
