"""``mbrig board``: write a board spec, render a printable board, test detection on images."""

from __future__ import annotations

import argparse
import io
import logging
from pathlib import Path

import numpy as np

from mbrig.calibrate.detect import Detection, detect_images, expand_images
from mbrig.errors import UsageError
from mbrig.fileio import atomic_write_bytes
from mbrig.formats.board import BoardSpec, load_board_spec, save_board_spec
from mbrig.tools.args import show_progress

DESCRIPTION = (
    "A board spec (TOML or JSON) says what was printed: squares x and y, square and marker "
    "length in mm, the ArUco dictionary and the legacy-pattern flag. `board make` renders it at "
    "true size with the spec and a 100 mm scale bar in the margin. Printers rescale: measure a "
    "printed square and put the measured size into the spec."
)
EPILOG = """\
examples:
  mbrig board spec --out board.toml --squares-x 11 --squares-y 8 --square-mm 20 --marker-mm 15
  mbrig board make --spec board.toml --out board.pdf --dpi 300
  mbrig board detect --spec board.toml calib/intrinsics/*.png
"""

log = logging.getLogger(__name__)


def register(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="board_cmd", metavar="ACTION")
    p = sub.add_parser("spec", help="write a board spec file", epilog="example:\n  mbrig board spec --out board.toml\n", formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="board.toml or board.json")
    p.add_argument("--squares-x", type=int, default=11)
    p.add_argument("--squares-y", type=int, default=8)
    p.add_argument("--square-mm", type=float, default=20.0)
    p.add_argument("--marker-mm", type=float, default=15.0)
    p.add_argument("--dictionary", default="DICT_5X5_1000")
    p.add_argument("--legacy", action="store_true", help="OpenCV < 4.6 layout (boards with an even number of rows)")
    p = sub.add_parser("make", help="render a printable board", epilog="example:\n  mbrig board make --spec board.toml --out board.pdf --dpi 300\n", formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--spec", required=True, help="board spec (.toml or .json)")
    p.add_argument("--out", required=True, help="board.pdf or board.png")
    p.add_argument("--dpi", type=int, default=300, help="raster resolution (default 300)")
    p = sub.add_parser("detect", help="detect the board in images and say what was found", epilog="example:\n  mbrig board detect --spec board.toml img1.png img2.png\n", formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--spec", required=True, help="board spec (.toml or .json)")
    p.add_argument("images", nargs="+", help="image files, folders of images or session folders (their calib/intrinsics)")


def _make(spec_path: str, out: str, dpi: int) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    spec = load_board_spec(spec_path)
    out_path = Path(out)
    fmt = out_path.suffix.lower().lstrip(".")
    if fmt not in ("pdf", "png"):
        raise UsageError(f"{out}: --out must end in .pdf or .png")
    if dpi < 72 or dpi > 1200:  # above 1200 dpi a page needs many GB to render; printers need <= 600
        raise UsageError(f"--dpi {dpi}: give 72..1200 (300-600 suits a laser printer)")
    bw_mm, bh_mm = spec.squares_x * spec.square_mm, spec.squares_y * spec.square_mm
    margin_mm = 15.0
    bottom_mm = 35.0
    page_w_mm = max(bw_mm, 100.0) + 2 * margin_mm
    page_h_mm = bh_mm + margin_mm + bottom_mm
    _check_page(spec_path, page_w_mm, page_h_mm, dpi)
    px_per_square = max(8, int(round(spec.square_mm / 25.4 * dpi)))
    img = spec.image(px_per_square)
    fig = plt.figure(figsize=(page_w_mm / 25.4, page_h_mm / 25.4), dpi=dpi)
    ax = fig.add_axes((margin_mm / page_w_mm, bottom_mm / page_h_mm, bw_mm / page_w_mm, bh_mm / page_h_mm))
    # "none": a PDF embeds the board image as it is (no resampling at --dpi: a quarter of the memory)
    ax.imshow(img, cmap="gray", vmin=0, vmax=255, interpolation="none")
    ax.set_axis_off()
    bar = fig.add_axes((margin_mm / page_w_mm, 12.0 / page_h_mm, 100.0 / page_w_mm, 3.0 / page_h_mm))
    bar.imshow(np.tile(np.array([0, 255] * 5, dtype=np.uint8), (1, 1)), cmap="gray", aspect="auto", interpolation="nearest")
    bar.set_yticks([])
    bar.set_xticks([-0.5, 4.5, 9.5], ["0", "50", "100 mm"], fontsize=6)
    text = (
        f"ChArUco {spec.squares_x}x{spec.squares_y}, square {spec.square_mm:g} mm, marker {spec.marker_mm:g} mm, "
        f"{spec.dictionary}, legacy={'true' if spec.legacy else 'false'}.  Scale bar: 100 mm (10 x 10 mm)."
    )
    fig.text(margin_mm / page_w_mm, 24.0 / page_h_mm, text, fontsize=7)
    fig.text(margin_mm / page_w_mm, 3.0 / page_h_mm, "Print at 100 % (no fit-to-page). Measure a square and put the measured size into the spec (square_mm).", fontsize=6)

    buf = io.BytesIO()
    fig.savefig(buf, format=fmt, dpi=dpi)
    plt.close(fig)
    atomic_write_bytes(out_path, buf.getvalue())
    return out_path


#: the largest page ``board make`` renders (mm a side: A0's long side is 1189) and its raster (pixels)
MAX_PAGE_MM = 2000.0
MAX_PAGE_MPX = 250.0


def _check_page(spec_path: str, page_w_mm: float, page_h_mm: float, dpi: int) -> None:
    """Refuse, before anything allocates, a page larger than :data:`MAX_PAGE_MM` a side or whose
    raster at ``dpi`` exceeds :data:`MAX_PAGE_MPX` megapixels (a board of 1 m squares at 300 dpi
    would need terabytes)."""
    mpx = (page_w_mm / 25.4 * dpi) * (page_h_mm / 25.4 * dpi) / 1e6
    if max(page_w_mm, page_h_mm) > MAX_PAGE_MM:
        raise UsageError(f"{spec_path}: the board's page would be {page_w_mm:.0f}x{page_h_mm:.0f} mm; at most "
                         f"{MAX_PAGE_MM:.0f} mm a side: use fewer or smaller squares (square_mm)")
    if mpx > MAX_PAGE_MPX:
        raise UsageError(f"--dpi {dpi}: the {page_w_mm:.0f}x{page_h_mm:.0f} mm page would be {mpx:.0f} megapixels "
                         f"(at most {MAX_PAGE_MPX:.0f}); lower --dpi (300 suits a laser printer)")


def run(args: argparse.Namespace) -> int:
    cmd = getattr(args, "board_cmd", None)
    if cmd == "spec":

        if Path(args.out).suffix.lower() not in (".toml", ".json"):
            raise UsageError(f"--out {args.out}: a board spec is board.toml or board.json (the readers go by the extension)")
        spec = BoardSpec(args.squares_x, args.squares_y, args.square_mm, args.marker_mm, args.dictionary, args.legacy)
        print(f"wrote {save_board_spec(spec, args.out)}")
        return 0
    if cmd == "make":
        path = _make(args.spec, args.out, args.dpi)
        print(f"wrote {path}: print at 100 %, measure a square, put the measured size into {args.spec}")
        return 0
    if cmd == "detect":

        spec = load_board_spec(args.spec)
        images = []  # a folder (or a session folder) stands for its images
        for name in args.images:
            images.extend(expand_images(name) if Path(name).is_dir() else [name])

        results = detect_images(images, spec, progress=show_progress())
        n_ok = 0
        for r in results:
            if isinstance(r, Detection):
                n_ok += 1
                print(f"{r.source}: {r.n_corners} corners, {r.n_markers} markers")
            else:
                print(f"{r.source}: {r.reason}")
        print(f"board found in {n_ok} of {len(results)} images")
        return 0 if n_ok else 1
    raise UsageError("name an action: spec, make or detect (see `mbrig board --help`)")
