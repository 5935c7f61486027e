"""``mbrig export CKPT --onnx FILE | --torchscript FILE``: inference-only graphs, checked."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from mbrig.errors import UsageError
from mbrig.tools.args import parse_size
from mbrig.train.export import export_onnx, export_torchscript
from mbrig.train.predict import load_model

__all__ = ["DESCRIPTION", "EPILOG", "register", "run"]

log = logging.getLogger(__name__)

DESCRIPTION = (
    "Writes the inference-only graph of a checkpoint: input 'image' (B,3,H,W) float32 RGB in [0,1],\n"
    "output 'disp' (B,1,H,W) disparity as a fraction of width. Each export is reloaded and compared\n"
    "with torch (TorchScript: another batch size; ONNX: ONNX Runtime, within 1e-4) and FILE.json\n"
    "beside it records the input size, the model and the focal length/baselines to convert to depth.\n"
    "ONNX needs the optional extra: pip install 'mbrig[onnx]'."
)
EPILOG = """\
example:
  mbrig export runs/multi --onnx multi.onnx
  mbrig export runs/multi/model.pt --torchscript multi.ts --size 256x512
  mbrig export runs/multi --onnx multi-plain.onnx --graph plain
"""


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", metavar="CKPT", help="a run folder or checkpoint file")
    parser.add_argument("--onnx", metavar="FILE", help="write an ONNX graph (dynamic batch, height, width)")
    parser.add_argument("--torchscript", metavar="FILE", help="write a frozen TorchScript graph")
    parser.add_argument("--size", metavar="HxW", help="example input size (default: the training size)")
    parser.add_argument("--overwrite", action="store_true", help="replace FILE (and FILE.json) if they exist")
    parser.add_argument("--graph", choices=("fast", "plain"), default="fast",
                        help="fast (default): the graph rewritten to do less work (sub-pixel upconvs, folded "
                             "BatchNorm), same output to float rounding; plain: exactly as trained")


def run(args: argparse.Namespace) -> int:
    if not args.onnx and not args.torchscript:
        raise UsageError("say what to write: --onnx FILE and/or --torchscript FILE")
    for flag, target in (("--torchscript", args.torchscript), ("--onnx", args.onnx)):
        if target:
            _check_target(flag, Path(target), args.overwrite)
    size = parse_size(args.size)
    loaded = load_model(args.checkpoint, device="cpu", graph=args.graph)
    checks = []
    if args.torchscript:
        checks.append(export_torchscript(loaded, args.torchscript, size))
    if args.onnx:
        checks.append(export_onnx(loaded, args.onnx, size))
    for c in checks:
        print(f"wrote {c.path} ({c.kind}, {loaded.description}): max |difference| vs torch {c.max_abs_diff:.2e} "
              f"on input {'x'.join(map(str, c.input_shape))} (limit {c.tolerance:g}); metadata {c.path}.json")
    return 0


def _check_target(flag: str, path: Path, overwrite: bool) -> None:
    """Before the model is loaded: ``path`` must name a file (not a folder), and an existing
    export (or its ``.json``) is replaced only with --overwrite."""
    if path.is_dir():
        raise UsageError(f"{flag} {path}: a folder; give a file name, e.g. {flag} {path / ('multi.ts' if flag == '--torchscript' else 'multi.onnx')}")
    sidecar = Path(str(path) + ".json")
    there = [p for p in (path, sidecar) if p.exists()]
    if there and not overwrite:
        raise UsageError(f"{flag} {path}: {' and '.join(str(p) for p in there)} already there; pass --overwrite to "
                         "replace, or choose another file")
    if sidecar.is_dir():
        raise UsageError(f"{flag} {path}: {sidecar} is a folder; the metadata cannot be written beside the export")
