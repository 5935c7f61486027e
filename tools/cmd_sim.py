"""``mbrig sim``: make and render virtual-rig scenes by hand."""

from __future__ import annotations

import argparse
import logging
import math
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from mbrig.errors import UsageError
from mbrig.fileio import atomic_write_image, atomic_write_json, atomic_write_npy
from mbrig.formats.board import load_board_spec
from mbrig.sim.scene.model import Realism
from mbrig.sim.scene.presets import PRESETS, make_scene
from mbrig.sim.scene.render import render
from mbrig.sim.scene.scene_json import load_scene, save_scene
from mbrig.sim.stats import PAIRS, preset_stats, virtual_set_stats

__all__ = ["DESCRIPTION", "EPILOG", "register", "run"]

if TYPE_CHECKING:
    from mbrig.sim.stats import SetStats

log = logging.getLogger(__name__)

DESCRIPTION = (
    "The virtual rig renders 3D scenes with exact ground-truth depth from wherever the simulated "
    "stage put the camera. `sim scene` writes a scene JSON from a preset (small-objects, cluttered, "
    "street, charuco) and a seed; edit it by hand if you like. `sim render` renders a scene from one or "
    "more stage positions: PREFIX.png (RGB as the webcam delivers it) and PREFIX_depth.npy (float32 "
    "metres along the optical axis, finite everywhere). `sim stats` reports what a preset's training "
    "set asks of a depth network: per pair the occluded and out-of-frame pixels, the disparity "
    "percentiles, and the depth histogram."
)
EPILOG = """\
examples:
  mbrig sim scene --preset small-objects --seed 3 --out scene.json
  mbrig sim render scene.json --position-mm 2 --out view2
  mbrig sim render scene.json --position-mm 0 2 10 --width 640 --height 360 --depth-png --out trip
  mbrig sim scene --preset charuco --seed 1 --board board.toml --out board_scene.json
  mbrig sim stats --preset cluttered --scenes 200 --width 256 --height 128
"""


def _add_scene(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "scene",
        help="write a scene JSON from a preset and a seed",
        description="Write a scene (camera, mount, lights, objects, realism) drawn from a preset and a seed.",
        epilog="example:\n  mbrig sim scene --preset street --seed 7 --out street7.json\n",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--preset", required=True, choices=sorted(PRESETS), help="what kind of scene")
    p.add_argument("--seed", type=int, default=0, help="random seed (same seed, same scene; default 0)")
    p.add_argument("--out", required=True, help="the scene JSON to write")
    p.add_argument("--width", type=int, help="frame width in px (intrinsics scaled; default the rig's 1280)")
    p.add_argument("--height", type=int, help="frame height in px (default the rig's 720)")
    p.add_argument("--ideal", action="store_true", help="no mount rotation, no lens distortion (rectified by construction)")
    p.add_argument("--clean", action="store_true", help="no noise, vignetting or JPEG")
    p.add_argument("--board", help="board spec (.toml/.json) for the charuco preset (default: 11x8, 20 mm)")


def _add_render(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "render",
        help="render a scene from stage positions: PREFIX.png and PREFIX_depth.npy",
        description=(
            "Render SCENE (a JSON written by `mbrig sim scene` or by hand) from the stage position(s) "
            "given. One position writes PREFIX.png and PREFIX_depth.npy; several write "
            "PREFIX_<X>mm.png and PREFIX_<X>mm_depth.npy for each."
        ),
        epilog="example:\n  mbrig sim render scene.json --position-mm 10 --out view10\n",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("scene", help="scene JSON file")
    p.add_argument("--position-mm", type=float, nargs="+", default=[0.0], metavar="X", help="stage position(s) in mm (default 0)")
    p.add_argument("--out", required=True, help="output prefix (folders are created)")
    p.add_argument("--width", type=int, help="render at this width (intrinsics scaled)")
    p.add_argument("--height", type=int, help="render at this height")
    p.add_argument("--clean", action="store_true", help="no noise, vignetting or JPEG")
    p.add_argument("--seed", type=int, help="noise seed (default: from the position)")
    p.add_argument("--depth-png", action="store_true", help="also write PREFIX_depth.png, a colour picture of the depth")


def _add_stats(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "stats",
        help="occluded pixels, disparity percentiles and depth histogram of a preset's scenes",
        description=(
            "For scenes SEED .. SEED+N-1 of a preset, as `mbrig bench depth` renders them (ideal mount, "
            "the render size, the preset's stage positions), the fraction of the reference view L's pixels "
            "hidden in each other view (small pair L-R1, wide pair L-R2) behind a nearer surface, and out of "
            "its frame, per scene and aggregated; the disparity percentiles (px) of each pair; and the "
            "depth histogram. Exact: each L point is tested along the other camera's ray with the "
            "renderer's own intersections. Or, with --set, the scenes of a set folder written by "
            "`mbrig bench depth` / write_virtual_set."
        ),
        epilog=("examples:\n  mbrig sim stats --preset small-objects --scenes 200 --width 256 --height 128\n"
                "  mbrig sim stats --preset street --scenes 50 --json street-stats.json\n"
                "  mbrig sim stats --set out/bench-depth/data\n"),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--preset", help="scene preset (small-objects, cluttered, street, charuco; default small-objects)")
    p.add_argument("--scenes", type=int, help="how many scenes (default 200)")
    p.add_argument("--seed", type=int, default=0, help="the first scene's seed (default 0, as bench depth)")
    p.add_argument("--width", type=int, help="render width in px (with --height; default 256x128, the CPU training size)")
    p.add_argument("--height", type=int, help="render height in px")
    p.add_argument("--positions-mm", type=float, nargs=3, metavar=("L", "R1", "R2"),
                   help="stage positions (default the preset's: 0 2 10, street 0 100 540)")
    p.add_argument("--set", metavar="FOLDER", help="a rendered set folder instead (its preset, seed, size and positions)")
    p.add_argument("--json", metavar="FILE", help="also write every figure, per scene too, as JSON")


def register(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="sim_action", metavar="ACTION")
    _add_scene(sub)
    _add_render(sub)
    _add_stats(sub)


def _check_size(args: argparse.Namespace) -> tuple[int, int] | None:
    if args.width is None and args.height is None:
        return None
    if args.width is None or args.height is None:
        raise UsageError("give both --width and --height (or neither)")
    if not (8 <= args.width <= 8192 and 8 <= args.height <= 8192):
        raise UsageError(f"--width/--height must be 8..8192 px, got {args.width}x{args.height}")
    return int(args.width), int(args.height)


def _run_scene(args: argparse.Namespace) -> int:
    overrides: dict[str, object] = {}
    size = _check_size(args)
    if size:
        overrides["width"], overrides["height"] = size
    if args.ideal:
        overrides["ideal"] = True
    if args.clean:
        overrides["realism"] = Realism.clean()
    if args.board:
        if args.preset != "charuco":
            raise UsageError("--board applies to --preset charuco only")

        overrides["board"] = load_board_spec(args.board)
    scene = make_scene(args.preset, seed=args.seed, **overrides)
    path = save_scene(scene, args.out)
    cam = scene.camera
    print(f"wrote {path}: {args.preset} seed {args.seed}, {len(scene.objects)} objects, {cam.width}x{cam.height} camera, HFOV {cam.hfov_deg:.1f} deg")
    return 0


def _depth_picture(depth: np.ndarray) -> np.ndarray:
    """A BGR picture of a depth map (inverse depth, turbo colours)."""

    inv = 1.0 / np.maximum(depth, 1e-6)
    lo, hi = np.percentile(inv, 1), np.percentile(inv, 99.5)
    u8 = np.clip((inv - lo) / max(hi - lo, 1e-9) * 255, 0, 255).astype(np.uint8)
    return cv2.applyColorMap(u8, cv2.COLORMAP_TURBO)


def _run_render(args: argparse.Namespace) -> int:
    scene = load_scene(args.scene)
    size = _check_size(args)
    if size:
        scene = scene.with_resolution(*size)
    if args.clean:
        scene = scene.with_realism(noise=False, vignetting=0.0, jpeg_quality=None)
    for x in args.position_mm:
        if not math.isfinite(x):
            raise UsageError(f"--position-mm must be finite, got {x}")
    prefix = args.out
    several = len(args.position_mm) > 1
    for x in args.position_mm:
        name = f"{prefix}_{x:g}mm" if several else prefix
        r = render(scene, x, rng=args.seed)
        Path(name).parent.mkdir(parents=True, exist_ok=True)
        atomic_write_image(f"{name}.png", np.ascontiguousarray(r.image[:, :, ::-1]))
        atomic_write_npy(f"{name}_depth.npy", r.depth)
        extra = ""
        if args.depth_png:
            atomic_write_image(f"{name}_depth.png", _depth_picture(r.depth))
            extra = f", {name}_depth.png"
        print(f"wrote {name}.png ({r.image.shape[1]}x{r.image.shape[0]}), {name}_depth.npy{extra}: "
              f"position {x:g} mm, depth {r.depth.min():.3f}..{r.depth.max():.3f} m")
    return 0


def _stats_request(args: argparse.Namespace) -> tuple[str, int, tuple[int, int]]:
    """The preset, scene count and size asked for, checked: one line for each mistake."""

    preset = args.preset or "small-objects"
    if preset not in PRESETS:
        raise UsageError(f"--preset {preset!r} unknown; one of {', '.join(PRESETS)}")
    n = 200 if args.scenes is None else int(args.scenes)
    if n <= 0:
        raise UsageError(f"--scenes must be > 0, got {n}")
    size = _check_size(args) or (256, 128)  # both or neither, 8..8192 px
    if args.positions_mm is not None and not all(math.isfinite(x) for x in args.positions_mm):
        raise UsageError(f"--positions-mm must be finite, got {args.positions_mm}")
    return preset, n, size


def _print_stats(stats: "SetStats") -> None:
    """The table: per pair occlusion and disparity, then the depth histogram."""

    w, h = stats.size
    seeds = f"seeds {stats.seeds[0]}-{stats.seeds[-1]}" if len(stats.seeds) > 1 else f"seed {stats.seeds[0]}"
    print(f"sim stats: {stats.preset}, {len(stats.seeds)} scenes ({seeds}), {w}x{h}, stage at "
          f"{'/'.join(f'{p:g}' for p in stats.positions_mm)} mm, ideal mount (as bench depth renders)")
    pct = "".join(f"p{q:g}".rjust(7) for q in stats.percentiles)
    print(f"{'':12}{'occluded %':>23}{'out of frame %':>17}  {'disparity (px)':>{7 * len(stats.percentiles) + 7}}")
    print(f"{'pair':<12}{'mean':>8}{'max (seed)':>15}{'mean':>9}{'max':>8}  {pct}{'max':>7}")
    for k, b in enumerate(stats.baselines_mm):
        occ, oof = 100 * stats.occluded[:, k], 100 * stats.out_of_frame[:, k]
        worst = f"{occ.max():.2f} ({stats.seeds[int(occ.argmax())]})"
        disp = "".join(f"{v:7.2f}" for v in stats.disparity_percentiles_px[k])
        print(f"{PAIRS[k] + f' {b:g} mm':<12}{occ.mean():>8.2f}{worst:>15}{oof.mean():>9.2f}{oof.max():>8.2f}  "
              f"{disp}{stats.disparity_max_px[k]:7.2f}")
    total = max(int(stats.depth_counts.sum()), 1)
    print(f"depth of L (m), {total} pixels; nearest {stats.depth_min_m:.3f} m")
    for lo, hi, c in zip(stats.depth_bins_m[:-1], stats.depth_bins_m[1:], stats.depth_counts):
        label = f"{lo:g}-{hi:g}" if math.isfinite(hi) else f">= {lo:g}"
        print(f"  {label:>10}  {100 * int(c) / total:6.2f} %  {'#' * int(round(50 * int(c) / total))}")


def _run_stats(args: argparse.Namespace) -> int:
    if args.set:
        if args.preset or args.scenes is not None or args.width is not None or args.height is not None or args.positions_mm:
            raise UsageError("--set takes its preset, scenes, size and positions from the folder: leave out "
                             "--preset/--scenes/--width/--height/--positions-mm")
        stats = virtual_set_stats(args.set)
    else:
        preset, n, size = _stats_request(args)
        stats = preset_stats(preset, n, size, args.seed, args.positions_mm)
    _print_stats(stats)
    if args.json:
        atomic_write_json(args.json, stats.to_dict())
        print(f"wrote {args.json}")
    w, h = stats.size
    for k, b in enumerate(stats.baselines_mm):
        occ, d = stats.occluded[:, k], stats.disparity_percentiles_px[k]
        q = dict(zip(stats.percentiles, d))
        print(f"SUMMARY sim-stats: {stats.preset} {w}x{h}, {len(stats.seeds)} scenes, {PAIRS[k]} pair {b:g} mm: occluded "
              f"{100 * occ.mean():.2f} % (max {100 * occ.max():.2f} %), out of frame {100 * stats.out_of_frame[:, k].mean():.2f} %, "
              f"disparity p50 {q[50.0]:.2f} px, p99 {q[99.0]:.2f} px")
    return 0


def run(args: argparse.Namespace) -> int:
    action = getattr(args, "sim_action", None)
    if action == "scene":
        return _run_scene(args)
    if action == "render":
        return _run_render(args)
    if action == "stats":
        return _run_stats(args)
    raise UsageError("name an action: `mbrig sim scene ...`, `mbrig sim render ...` or `mbrig sim stats ...` (see mbrig sim --help)")
