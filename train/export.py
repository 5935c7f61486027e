"""Export the inference graph (encoder + decoder 3) to TorchScript or ONNX, and check it.

Both graphs take ``image``: (B, 3, H, W) float32 RGB in [0, 1], H and W divisible by the
encoder's multiple (the training size is the one checked), and return ``disp``: (B, 1, H, W)
float32 disparity as a fraction of the image width. Depth is ``f_px * B / (disp * W)`` with
the focal length and the baseline written beside the graph in ``FILE.json`` (when the checkpoint
knows them).

ONNX uses the TorchScript-based exporter of ``torch.onnx`` (no onnxscript needed), opset 17,
with dynamic batch, height and width; the export is checked with ONNX Runtime against torch on
a random input (max abs difference <= 1e-4). onnx and onnxruntime are an optional extra:
``pip install 'mbrig[onnx]'``.
"""

from __future__ import annotations

import io
import logging
import os
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from mbrig.fileio import atomic_write_bytes, atomic_write_json
from mbrig.imagesize import ImageSize
from mbrig.train.errors import TrainError
from mbrig.train.predict import LoadedModel

__all__ = ["ExportError", "ExportCheck", "example_input", "export_torchscript", "export_onnx", "onnx_available", "run_onnx",
           "trace_torchscript", "write_onnx"]

log = logging.getLogger(__name__)

ONNX_OPSET = 17
TOLERANCE = 1e-4


class ExportError(TrainError):
    """An export cannot be made or does not reproduce torch's output."""


@dataclass(frozen=True)
class ExportCheck:
    """The result of checking an exported graph against eager torch on the same input."""

    path: Path
    kind: str  # "torchscript" or "onnx"
    input_shape: tuple[int, ...]
    max_abs_diff: float
    tolerance: float

    @property
    def ok(self) -> bool:
        return self.max_abs_diff <= self.tolerance


def example_input(loaded: LoadedModel, size: tuple[int, int] | None = None, batch: int = 1, seed: int = 0) -> torch.Tensor:
    """A random (batch, 3, H, W) image in [0, 1] at ``size`` or the model's training size."""
    hw = ImageSize(*(size or loaded.input_size or (256, 512)))
    m = loaded.multiple
    if not hw.divisible_by(m):
        raise ExportError(f"export size {hw[0]}x{hw[1]} must be divisible by {m} for the {loaded.encoder} encoder")
    g = torch.Generator().manual_seed(seed)
    return torch.rand(batch, 3, hw[0], hw[1], generator=g)


def _sidecar(loaded: LoadedModel, path: Path, kind: str, shape: tuple[int, ...], check: float | None) -> None:
    meta: dict[str, Any] = {
        "format": kind,
        "input": {"name": "image", "shape": list(shape), "dtype": "float32", "range": [0.0, 1.0], "layout": "NCHW RGB"},
        "output": {"name": "disp", "unit": "fraction of image width", "shape": [shape[0], 1, shape[2], shape[3]]},
        "model": loaded.description,
        "kind": loaded.kind,
        "pair": loaded.pair,
        "encoder": loaded.encoder,
        "input_multiple": loaded.multiple,
        "checkpoint": loaded.source,
        "depth": "f_px * baseline_m / (disp * width_px)",
        "max_abs_diff_vs_torch": check,
    }
    if loaded.geometry is not None:
        g = loaded.geometry
        meta["geometry"] = {**g.to_dict(), "baseline_mm_for_output": loaded.baseline_mm(g)}
    atomic_write_json(Path(str(path) + ".json"), meta)


def _eager(loaded: LoadedModel, x: torch.Tensor) -> torch.Tensor:
    with torch.inference_mode():
        return loaded.module(x).clone()


def _checked(loaded: LoadedModel, path: Path, kind: str, traced_shape: tuple[int, ...], got: torch.Tensor,
             x: torch.Tensor, hint: str) -> ExportCheck:
    """Compare an export's output ``got`` on ``x`` with eager torch, write the sidecar, raise if off."""
    diff = float((got - _eager(loaded, x)).abs().max())
    _sidecar(loaded, path, kind, traced_shape, diff)
    check = ExportCheck(path, kind, tuple(x.shape), diff, TOLERANCE)
    if not check.ok:
        what = "TorchScript" if kind == "torchscript" else "ONNX Runtime"
        raise ExportError(f"{path}: {what} output differs from torch by {diff:.2e} (> {TOLERANCE:g}){hint}")
    return check


def trace_torchscript(module: nn.Module, x: torch.Tensor) -> torch.jit.ScriptModule:
    """The inference graph traced on ``x`` and frozen, as ``mbrig export --torchscript`` saves it."""
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return torch.jit.freeze(torch.jit.trace(module, x, check_trace=False).eval())


def write_onnx(module: nn.Module, x: torch.Tensor, path: str | Path) -> None:
    """Write the graph as ``mbrig export --onnx`` does (opset 17, dynamic batch/height/width),
    unchecked: :func:`export_onnx` adds the checks and the atomic write."""
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module, (x,), str(path), dynamo=False, opset_version=ONNX_OPSET,
            input_names=["image"], output_names=["disp"],
            dynamic_axes={"image": {0: "batch", 2: "height", 3: "width"}, "disp": {0: "batch", 2: "height", 3: "width"}},
            do_constant_folding=True,
        )


def export_torchscript(loaded: LoadedModel, path: str | Path, size: tuple[int, int] | None = None) -> ExportCheck:
    """Trace the inference graph to TorchScript, save atomically, reload and compare with eager."""
    path = Path(path)
    x = example_input(loaded, size)
    traced = trace_torchscript(loaded.module.eval(), x)
    buf = io.BytesIO()  # saved in memory, then written like every other file (fsynced, ordinary permissions)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.jit.save(traced, buf)
    atomic_write_bytes(path, buf.getvalue())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        reloaded = torch.jit.load(str(path), map_location="cpu")
    x2 = example_input(loaded, size, batch=2, seed=1)  # another batch size than traced
    with torch.inference_mode():
        got = reloaded(x2)
    return _checked(loaded, path, "torchscript", tuple(x.shape), got, x2, "")


def onnx_available() -> bool:
    """Whether onnx and onnxruntime import (the optional extra)."""
    try:
        import onnx  # noqa: F401
        import onnxruntime  # noqa: F401
    except ImportError:
        return False
    return True


def run_onnx(path: str | Path, x: torch.Tensor, threads: int = 0) -> torch.Tensor:
    """Run an exported graph with ONNX Runtime on CPU."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    if threads:
        opts.intra_op_num_threads = threads
    sess = ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])
    (out,) = sess.run(["disp"], {"image": x.numpy()})
    return torch.from_numpy(out)


def export_onnx(loaded: LoadedModel, path: str | Path, size: tuple[int, int] | None = None) -> ExportCheck:
    """Export to ONNX (dynamic batch/height/width), validate with onnx.checker and compare
    ONNX Runtime's output with torch's (<= 1e-4)."""
    if not onnx_available():
        raise ExportError("ONNX export needs onnx and onnxruntime: pip install 'mbrig[onnx]' (or onnx onnxruntime)")
    import onnx

    path = Path(path)
    module = loaded.module.eval()
    x = example_input(loaded, size)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".onnx", dir=path.parent)
    os.close(fd)
    try:
        write_onnx(module, x, tmp)
        model = onnx.load(tmp)
        onnx.checker.check_model(model)
        data = Path(tmp).read_bytes()
    finally:
        Path(tmp).unlink(missing_ok=True)
    atomic_write_bytes(path, data)
    return _checked(loaded, path, "onnx", tuple(x.shape), run_onnx(path, x), x, "; try another opset")
