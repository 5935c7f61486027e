"""``mbrig bench capture``: the capture loop's time per scene above the physical minimum.

On the virtual rig at real-time scale (the simulated stage moves at its configured speed and
acceleration in real seconds), the benchmark captures scenes twice in the same process:

* a bare loop (move and wait, settle, flush, grab; nothing written): the baseline;
* the capture engine (the same, plus meta, fsynced atomic writes, depth, journal).

The physical minimum of a scene is the stage motion (rest-to-rest trapezoids at the device's
maxspeed and accel, read from it) + the settle time + the camera's own time for the flushed
and averaged frames (measured: the virtual camera renders; a webcam at ``--fps`` would take
frames/fps, printed for reference). What is left is the loop's own cost: polling latency,
protocol round trips, encoding and fsyncing files, the journal. The summary gives the
engine's time above the minimum as a ratio (the issue's target is <= 10 %) and the engine
against the bare loop.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from mbrig.capture.camera import CameraSettings, grab_average
from mbrig.capture.engine import CaptureEngine
from mbrig.capture.plan import CapturePlan
from mbrig.capture.session_run import open_scene_session
from mbrig.errors import UsageError
from mbrig.formats.session import SessionFolder
from mbrig.sim.virtual_rig import SimRigConfig, open_sim_rig
from mbrig.sim.zaber.motion import move_time_s

__all__ = ["HELP", "DESCRIPTION", "EPILOG", "register", "run"]

HELP = "capture loop: time per scene above the physical minimum (virtual rig, real-time stage)"
DESCRIPTION = __doc__
EPILOG = """\
example:
  mbrig bench capture --scenes 3
  mbrig bench capture --scenes 5 --settle-ms 300 --average 2 --serpentine
"""


class _TimedCamera:
    """Delegates to a camera and adds up the wall time spent in flush and grab."""

    def __init__(self, camera: Any) -> None:
        self._camera = camera
        self.seconds = 0.0
        self.frames = 0

    def __getattr__(self, name: str) -> Any:
        return getattr(self._camera, name)

    @property
    def buffer_size(self) -> int:
        return self._camera.buffer_size

    def flush(self, n: int) -> None:
        t = time.perf_counter()
        self._camera.flush(n)
        self.seconds += time.perf_counter() - t
        self.frames += n

    def grab(self) -> np.ndarray:
        t = time.perf_counter()
        try:
            return self._camera.grab()
        finally:
            self.seconds += time.perf_counter() - t
            self.frames += 1


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenes", type=int, default=3, help="scenes per loop (default 3)")
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--settle-ms", type=float, default=300.0)
    parser.add_argument("--average", type=int, default=1)
    parser.add_argument("--flush", type=int, default=None, help="frames flushed after a move (default buffer+2)")
    parser.add_argument("--fps", type=float, default=30.0, help="frame rate of the webcam the minimum assumes")
    parser.add_argument("--serpentine", action="store_true")
    parser.add_argument("--time-scale", type=float, default=1.0, help="1 = real time (the measurement); more for a smoke run")
    parser.add_argument("--out", default=None, help="session folder to write (default: a temporary one)")


Rows = list[tuple[float, float]]  # (measured s, physical minimum s) per scene
MinFn = Callable[[float, list[float], float], float]


def run(args: argparse.Namespace) -> int:
    if args.scenes < 1:
        raise UsageError(f"--scenes must be >= 1, got {args.scenes}")
    if not args.time_scale > 0:
        raise UsageError(f"--time-scale must be > 0, got {args.time_scale:g}")
    plan = CapturePlan(settle_s=args.settle_ms / 1000.0, average_frames=args.average, flush_frames=args.flush,
                       serpentine=args.serpentine)
    cfg = SimRigConfig(width=args.width, height=args.height, time_scale=args.time_scale, seed=1)
    settings = CameraSettings(width=args.width, height=args.height, fourcc="YUYV")
    tmp = tempfile.TemporaryDirectory(prefix="mbrig-bench-capture-") if args.out is None else None
    out = Path(args.out) if args.out else Path(tmp.name) / "S"  # type: ignore[union-attr]
    try:
        with open_sim_rig(cfg, settings) as rig:
            stage = rig.stage
            vmax, amax = stage.maxspeed_mm_s(), stage.accel_mm_s2()
            camera = _TimedCamera(rig.camera)
            n_flush = plan.flush_count(camera.buffer_size)

            def physical_min(start_mm: float, order: list[float], camera_s: float) -> float:
                motion = sum(move_time_s(b - a, vmax, amax) for a, b in zip([start_mm] + order[:-1], order)) / args.time_scale
                return motion + len(order) * plan.settle_s + camera_s

            bare = _bare_loop(rig, camera, plan, args.scenes, physical_min)
            eng, check = _engine_loop(rig, camera, plan, out, args.scenes, physical_min)
    finally:
        if tmp is not None:
            tmp.cleanup()
    _report(args, plan, camera, n_flush, (vmax, amax), bare, eng, check)
    return 0


def _bare_loop(rig: Any, camera: _TimedCamera, plan: Any, scenes: int, physical_min: MinFn) -> Rows:
    """The baseline: move and wait, settle, flush, grab; nothing written."""

    stage, n_flush = rig.stage, plan.flush_count(camera.buffer_size)
    bare: Rows = []
    for i in range(scenes):
        if rig.before_scene is not None:
            rig.before_scene(10_000 + i)
        start = stage.position_mm()
        order = [ev.position_mm for ev in plan.views(i, start)]
        cam0 = camera.seconds
        t = time.perf_counter()
        for pos in order:
            stage.move_to(pos, wait=True)
            time.sleep(plan.settle_s)
            camera.flush(n_flush)
            grab_average(camera, plan.average_frames)
        bare.append((time.perf_counter() - t, physical_min(start, order, camera.seconds - cam0)))
    return bare


def _engine_loop(rig: Any, camera: _TimedCamera, plan: Any, out: Path, scenes: int, physical_min: MinFn) -> tuple[Rows, Any]:
    """The capture engine into session ``out`` (continued if it exists); returns the rows and the
    session check after the run."""

    stage = rig.stage
    folder = SessionFolder(out)
    first = open_scene_session(folder, plan, rig=rig.info, camera=rig.camera_record, stage=rig.stage_record,
                               resume=folder.exists())
    eng: Rows = []
    with CaptureEngine(stage, camera, folder, plan, depth_source=rig.depth_source, camera_meta=rig.camera_meta,
                       frame_size=rig.frame_size) as engine:
        for i in range(first, first + scenes):
            extra = rig.before_scene(i) if rig.before_scene else {}
            start = stage.position_mm()
            order = [ev.position_mm for ev in plan.views(i, start)]
            cam0 = camera.seconds
            t = time.perf_counter()
            engine.capture_scene(i, extra)
            eng.append((time.perf_counter() - t, physical_min(start, order, camera.seconds - cam0)))
    return eng, folder.check()


def _report(args: argparse.Namespace, plan: Any, camera: _TimedCamera, n_flush: int, motion: tuple[float, float],
            bare: Rows, eng: Rows, check: Any) -> None:
    """Print the per-scene table and the SUMMARY line."""
    vmax, amax = motion
    frames_per_view = n_flush + plan.average_frames

    def over(rows: Rows) -> float:
        return statistics.median((m - p) / p for m, p in rows)

    print(f"virtual rig, time scale {args.time_scale:g}, {args.width}x{args.height}, stage {vmax:.1f} mm/s, {amax:.0f} mm/s^2")
    print(f"plan {list(plan.positions_mm)} mm, settle {plan.settle_s * 1000:.0f} ms, {n_flush} flushed + "
          f"{plan.average_frames} averaged frames per view, serpentine {plan.serpentine}")
    print(f"camera time per view: virtual {camera.seconds / max(1, camera.frames) * frames_per_view * 1000:.0f} ms "
          f"(a {args.fps:g} fps webcam: {frames_per_view / args.fps * 1000:.0f} ms)")
    print(f"{'loop':<8}{'scene':>6}{'measured s':>12}{'minimum s':>11}{'above':>9}")
    for name, rows in (("bare", bare), ("engine", eng)):
        for i, (m, p) in enumerate(rows):
            print(f"{name:<8}{i:>6}{m:>12.3f}{p:>11.3f}{(m - p) / p * 100:>8.1f}%")
    ratio = statistics.median(m for m, _ in eng) / statistics.median(m for m, _ in bare)
    print(f"session check after the run: {'OK' if check.ok else 'NOT OK'} ({check.files_checked} files)")
    print(f"SUMMARY capture: engine {over(eng) * 100:.1f}% above the physical minimum per scene (target <= 10%); "
          f"bare loop {over(bare) * 100:.1f}%; engine/bare {ratio:.3f}")
