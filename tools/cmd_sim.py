"""``mbrig sim``: make and render virtual-rig scenes by hand."""

from __future__ import annotations

import argparse
import logging
import math
from pathlib import Path

import numpy as np

from mbrig.errors import UsageError

__all__ = ["HELP", "DESCRIPTION", "EPILOG", "register", "run"]

log = logging.getLogger(__name__)

HELP = "virtual rig: write a scene (preset + seed) or render one with exact depth"
DESCRIPTION = (
    "The virtual rig renders 3D scenes with exact ground-truth depth from wherever the simulated "
    "stage put the camera. `sim scene` writes a scene JSON from a preset (small-objects, street, "
    "charuco) and a seed; edit it by hand if you like. `sim render` renders a scene from one or "
    "more stage positions: PREFIX.png (RGB as the webcam delivers it) and PREFIX_depth.npy (float32 "
    "metres along the optical axis, finite everywhere)."
)
EPILOG = """\
examples:
  mbrig sim scene --preset small-objects --seed 3 --out scene.json
  mbrig sim render scene.json --position-mm 2 --out view2
  mbrig sim render scene.json --position-mm 0 2 10 --width 640 --height 360 --depth-png --out trip
  mbrig sim scene --preset charuco --seed 1 --board board.toml --out board_scene.json
"""


def _add_scene(sub: argparse._SubParsersAction) -> None:
    from mbrig.sim.scene.presets import PRESETS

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


def register(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="sim_action", metavar="ACTION")
    _add_scene(sub)
    _add_render(sub)


def _check_size(args: argparse.Namespace) -> tuple[int, int] | None:
    if args.width is None and args.height is None:
        return None
    if args.width is None or args.height is None:
        raise UsageError("give both --width and --height (or neither)")
    if not (8 <= args.width <= 8192 and 8 <= args.height <= 8192):
        raise UsageError(f"--width/--height must be 8..8192 px, got {args.width}x{args.height}")
    return int(args.width), int(args.height)


def _run_scene(args: argparse.Namespace) -> int:
    from mbrig.sim.scene.presets import make_scene
    from mbrig.sim.scene.model import Realism, save_scene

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
        from mbrig.formats.board import load_board_spec

        overrides["board"] = load_board_spec(args.board)
    scene = make_scene(args.preset, seed=args.seed, **overrides)
    path = save_scene(scene, args.out)
    cam = scene.camera
    print(f"wrote {path}: {args.preset} seed {args.seed}, {len(scene.objects)} objects, {cam.width}x{cam.height} camera, HFOV {cam.hfov_deg:.1f} deg")
    return 0


def _depth_picture(depth: np.ndarray) -> np.ndarray:
    """A BGR picture of a depth map (inverse depth, turbo colours)."""
    import cv2

    inv = 1.0 / np.maximum(depth, 1e-6)
    lo, hi = np.percentile(inv, 1), np.percentile(inv, 99.5)
    u8 = np.clip((inv - lo) / max(hi - lo, 1e-9) * 255, 0, 255).astype(np.uint8)
    return cv2.applyColorMap(u8, cv2.COLORMAP_TURBO)


def _run_render(args: argparse.Namespace) -> int:
    from mbrig.sim.scene.render import render
    from mbrig.sim.scene.model import load_scene
    from mbrig.fileio import atomic_write_image, atomic_write_npy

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


def run(args: argparse.Namespace) -> int:
    action = getattr(args, "sim_action", None)
    if action == "scene":
        return _run_scene(args)
    if action == "render":
        return _run_render(args)
    raise UsageError("name an action: `mbrig sim scene ...` or `mbrig sim render ...` (see mbrig sim --help)")
