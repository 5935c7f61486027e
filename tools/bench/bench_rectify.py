"""``mbrig bench rectify``: ``rectify_session`` against a bare OpenCV read + remap + write loop.

Both process the same 1280x720 triplets (PNG) of a generated session with the same remap
tables (CV_16SC2, bilinear): the bare loop is ``cv2.imread`` -> ``cv2.remap`` ->
``cv2.imwrite`` per view, one thread; mbrig is ``rectify_session`` (journal-aware scene list,
size checks, atomic fsynced writes, resumability stamp) with one thread, then with
``--workers`` threads. Each is run ``--repeats`` times alternately; the best time counts.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from mbrig.calibrate.board_views import default_camera, noise_texture
from mbrig.calibrate.rectify import compute_rectification
from mbrig.calibrate.rectify_session import Rectifier, rectify_session, scene_jobs
from mbrig.errors import UsageError
from mbrig.formats.rectified import RectifiedSet

HELP = "rectification throughput of mbrig vs. a bare OpenCV read+remap+write loop (1280x720 triplets)"
DESCRIPTION = __doc__
EPILOG = "example:\n  mbrig bench rectify --scenes 12 --workers 2\n"


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenes", type=int, default=12, help="triplets (default 12)")
    parser.add_argument("--width", type=int, default=1280)
    parser.add_argument("--height", type=int, default=720)
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="threads for the parallel mbrig run")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--dir", help="work folder (default: a temporary folder)")


def _make_session(root: Path, n: int, size: tuple[int, int]):
    cam = default_camera(size)
    rng = np.random.default_rng(0)
    base = noise_texture(rng, (size[0] + 64, size[1]))
    for s in range(n):
        d = root / "scenes" / f"{s:04d}"
        d.mkdir(parents=True)
        for k, shift in enumerate((0, 6, 30)):
            img = np.roll(base, s * 7, axis=0)[:, shift : shift + size[0]]
            cv2.imwrite(str(d / f"pos{k}.png"), img)
    axis = np.array([0.999, 0.02, 0.03])
    centres = [p * axis for p in (0.0, 2.0, 10.0)]
    return compute_rectification(cam, centres)


def _bare_loop(jobs, maps, out_root: Path) -> None:
    for j in jobs:
        out = out_root / j.name
        out.mkdir(parents=True, exist_ok=True)
        for i, (path, name) in enumerate(zip(j.views, ("L", "R1", "R2"))):
            img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            m1, m2 = maps[i]
            cv2.imwrite(str(out / f"{name}.png"), cv2.remap(img, m1, m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT))


def run(args: argparse.Namespace) -> int:
    if min(args.scenes, args.workers, args.repeats) < 1 or min(args.width, args.height) < 16:
        raise UsageError("--scenes, --workers and --repeats must be >= 1 and --width/--height >= 16")
    size = (args.width, args.height)
    root = Path(args.dir) if args.dir else Path(tempfile.mkdtemp(prefix="mbrig-bench-rectify-"))
    try:
        rect = _make_session(root / "S", args.scenes, size)
        jobs = scene_jobs(root / "S")
        maps = Rectifier(rect).maps
        times = {"bare": [], "mbrig-1": [], f"mbrig-{args.workers}": []}
        for _ in range(args.repeats):
            for key in times:
                shutil.rmtree(RectifiedSet(root / "S").path, ignore_errors=True)
                shutil.rmtree(root / "bare", ignore_errors=True)
                t0 = time.perf_counter()
                if key == "bare":
                    _bare_loop(jobs, maps, root / "bare")
                else:
                    rectify_session(root / "S", rect, workers=int(key.split("-")[1]), force=True)
                times[key].append(time.perf_counter() - t0)
        n_views = 3 * args.scenes
        best = {k: min(v) for k, v in times.items()}
        print(f"{args.scenes} triplets of {size[0]}x{size[1]} PNG, best of {args.repeats}:")
        for k, t in best.items():
            print(f"  {k:>10}: {t:.3f} s  ({n_views / t:.1f} views/s)")
        r1 = best["bare"] / best["mbrig-1"]
        rn = best["bare"] / best[f"mbrig-{args.workers}"]
        print(f"throughput ratio mbrig/bare: {r1:.2f} with 1 thread, {rn:.2f} with {args.workers} threads (goal >= 0.8)")
        print(f"SUMMARY rectify: mbrig 1-thread {r1:.2f}x, {args.workers}-thread {rn:.2f}x the bare OpenCV loop ({size[0]}x{size[1]} triplets, goal >= 0.8x)")
    finally:
        if not args.dir:
            shutil.rmtree(root, ignore_errors=True)
    return 0
