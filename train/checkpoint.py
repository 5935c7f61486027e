"""Checkpoints: written atomically, read with ``torch.load(weights_only=True)``.

A checkpoint is one ``torch.save`` of a plain dict (tensors, str, int, float, bool, None, lists and
dicts only, so ``weights_only=True`` loads it without unpickling code)::

    format: "mbrig-checkpoint", version: 1
    kind: "train" (last.pt: everything to resume) or "model" (model.pt: weights for eval/predict)
    config: TrainConfig.to_dict()  (model, loss, data, optim, ...)
    model: the model's state_dict; in model.pt only what inference needs (see below)
    weights: "full" (the default when absent) or "inference"
    rig: {"baselines_mm": [small, wide] | None, "K_rect": 3x3 | None, "rect_size": [w, h] | None,
          "focal_px": fx at rect_size | None, "focal_px_train": fx at the training width | None,
          "train_size": [w, h], "source": ...}
    data: {"fingerprint": str, "sessions": [str], "n_train": int, "n_val": int, "n_test": int}
    epoch, step, step_in_epoch, total_steps: ints (epoch/step_in_epoch: where training goes on)
    created, torch_version, mbrig_version: str; loss: the last logged loss (float)
    train only: optimizer, scheduler, scaler (state dicts), rng {"torch", "numpy", "python", "cuda"}

The payload is laid out by :func:`mbrig.train.train_state.checkpoint_payload` (the one builder,
for both kinds). ``RUN/last.pt`` is written during training (and kept when a NaN loss stops it); ``RUN/model.pt``
when training ends. :func:`load_checkpoint` accepts either, or the RUN folder.

last.pt holds the whole model and the optimiser's two Adam moments (three times the weights: a
VGG multi last.pt is about 800 MB), all needed to resume. model.pt holds only the weights that
inference and evaluation use (:func:`inference_state_dict`): for the multi model the encoder and
decoder 3 (decoders 1 and 2 only shape the training loss): 48 % of the weights with the VGG
encoder, 69 % with ResNet-18; the single model's one decoder is kept whole. Older model.pt files
with every weight still load.
"""

from __future__ import annotations

import datetime as _dt
import io
import logging
import os
import random
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mbrig import __version__
from mbrig.fileio import atomic_write_bytes
from mbrig.formats.run import LAST_FILE, MODEL_FILE
from mbrig.train.errors import CheckpointError
from mbrig.train.models import build_model
from mbrig.train.train_config import TrainConfig

__all__ = [
    "FORMAT",
    "VERSION",
    "save_checkpoint",
    "read_checkpoint",
    "load_checkpoint",
    "resolve_checkpoint",
    "capture_rng_state",
    "restore_rng_state",
    "TRAINING_ONLY_MODULES",
    "inference_state_dict",
]

log = logging.getLogger(__name__)

FORMAT = "mbrig-checkpoint"
VERSION = 1

#: Submodules of each model kind that only the training loss uses (model.pt leaves them out).
TRAINING_ONLY_MODULES: dict[str, tuple[str, ...]] = {"multi": ("decoder_small", "decoder_wide"), "single": ()}


def inference_state_dict(state_dict: dict[str, torch.Tensor], kind: str) -> dict[str, torch.Tensor]:
    """``state_dict`` without the submodules only training uses (:data:`TRAINING_ONLY_MODULES`):
    for ``multi`` the encoder and decoder 3 (``decoder_multi``) stay; ``single`` keeps all."""
    drop = tuple(f"{m}." for m in TRAINING_ONLY_MODULES.get(kind, ()))
    return {k: v for k, v in state_dict.items() if not k.startswith(drop)}


def capture_rng_state() -> dict[str, Any]:
    """The torch, numpy and python RNG states as checkpoint-safe values."""
    np_state = np.random.get_state()
    py_state = random.getstate()
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": {"key": torch.from_numpy(np.asarray(np_state[1], dtype=np.int64)), "pos": int(np_state[2]),
                  "has_gauss": int(np_state[3]), "cached_gaussian": float(np_state[4])},
        "python": {"version": int(py_state[0]), "state": [int(x) for x in py_state[1]],
                   "gauss": None if py_state[2] is None else float(py_state[2])},
        "cuda": [],
    }
    if torch.cuda.is_available():
        state["cuda"] = [s.cpu() for s in torch.cuda.get_rng_state_all()]
    return state


def restore_rng_state(state: dict[str, Any]) -> None:
    """Inverse of :func:`capture_rng_state`."""
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state(("MT19937", n["key"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached_gaussian"]))
    p = state["python"]
    random.setstate((p["version"], tuple(p["state"]), p["gauss"]))
    if state.get("cuda") and torch.cuda.is_available() and len(state["cuda"]) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_checkpoint(path: str | os.PathLike[str], payload: dict[str, Any]) -> Path:
    """Write ``payload`` (plain values and tensors; see the module doc) atomically to ``path``.

    Tensors are moved to the CPU; the file is either the old one or the complete new one.
    """
    body = {"format": FORMAT, "version": VERSION,
            "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "torch_version": str(torch.__version__), "mbrig_version": _mbrig_version(), **payload}
    bio = io.BytesIO()
    torch.save(_to_cpu(body), bio)
    return atomic_write_bytes(path, bio.getvalue())


def _mbrig_version() -> str:
    return str(__version__)


def _to_cpu(obj: Any) -> Any:
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu()
    if isinstance(obj, dict):
        return {k: _to_cpu(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_to_cpu(v) for v in obj)
    if isinstance(obj, str):
        return str(obj)  # str subclasses (e.g. torch.__version__) would need unpickling code
    if isinstance(obj, Path):
        return str(obj)
    return obj


def resolve_checkpoint(path: str | os.PathLike[str]) -> Path:
    """A checkpoint file from a file or a RUN folder (model.pt, else last.pt)."""
    p = Path(path)
    if p.is_dir():
        for name in (MODEL_FILE, LAST_FILE):
            if (p / name).is_file():
                return p / name
        raise CheckpointError(f"{p}: no model.pt or last.pt in this run folder; train with `mbrig train --out {p}`")
    if not p.is_file():
        raise CheckpointError(f"{p}: no such checkpoint (give a .pt file or a RUN folder)")
    return p


def _refuse_export(p: Path) -> None:
    """A TorchScript export (``mbrig export --torchscript``: a zip holding ``constants.pkl`` and
    ``code/``) given as a checkpoint is one clear line, not torch's warning."""
    if not zipfile.is_zipfile(p):
        return
    try:
        with zipfile.ZipFile(p) as z:
            names = z.namelist()
    except (OSError, zipfile.BadZipFile):
        return
    if any(n.endswith("/constants.pkl") or "/code/" in n for n in names):
        raise CheckpointError(f"{p}: a TorchScript export (from `mbrig export --torchscript`), not a checkpoint; give "
                              "the RUN folder or its model.pt (load an export with torch.jit.load)")


def read_checkpoint(path: str | os.PathLike[str], map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """The checkpoint dict, loaded with ``weights_only=True``; a foreign or corrupt file is an error."""
    p = resolve_checkpoint(path)
    _refuse_export(p)
    try:
        # mmap: tensors are read on use (a resume reads last.pt once and keeps it while training;
        # an atomic rewrite later replaces the file's name, never the mapped bytes).
        ckpt = torch.load(p, map_location=map_location, weights_only=True, mmap=True)
    except Exception as exc:  # noqa: BLE001 - torch raises many kinds for a bad file
        lines = [ln for ln in str(exc).splitlines() if ln.strip()] or [""]
        reason = next((ln.strip() for ln in lines if "error" in ln.lower()), lines[-1].strip())[:160]
        raise CheckpointError(f"{p}: not a readable checkpoint ({type(exc).__name__}: {reason}); "
                              "it may be truncated or from another program") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise CheckpointError(f"{p}: not an mbrig checkpoint (no format tag {FORMAT!r})")
    if int(ckpt.get("version", 0)) > VERSION:
        raise CheckpointError(f"{p}: checkpoint version {ckpt.get('version')} is newer than this mbrig reads ({VERSION}); upgrade mbrig")
    for key in ("config", "model"):
        if key not in ckpt:
            raise CheckpointError(f"{p}: checkpoint has no {key!r} entry; it is incomplete")
    ckpt["path"] = str(p)
    return ckpt


def load_checkpoint(path: str | os.PathLike[str], map_location: str | torch.device = "cpu"):
    """(model in eval mode, TrainConfig, meta) from a checkpoint file or RUN folder.

    meta holds everything else evaluation and prediction need: "rig" (baselines_mm, focal_px,
    focal_px_train, rect_size, train_size), "data", "epoch", "step", "path", "kind", and
    "weights": "full", or "inference" for a model.pt without the training-only decoders (then
    ``model.infer`` works and ``model(L)``, which needs decoders 1 and 2, raises CheckpointError).
    """

    ckpt = read_checkpoint(path, map_location)
    cfg = TrainConfig.from_dict(ckpt["config"])
    model = build_model(cfg.model)
    inference_only = ckpt.get("weights") == "inference"
    if inference_only:  # model.pt: the training-only decoders are not stored; forward() would need them
        for name in TRAINING_ONLY_MODULES.get(cfg.model.kind, ()):
            setattr(model, name, _NotStored(name, ckpt["path"]))
    try:
        model.load_state_dict(ckpt["model"])
    except RuntimeError as exc:
        raise CheckpointError(f"{ckpt['path']}: weights do not fit the {cfg.model.kind}/{cfg.model.encoder} model "
                              f"({str(exc).splitlines()[0][:120]})") from None
    model.to(map_location).eval()
    meta = {k: v for k, v in ckpt.items() if k not in ("model", "optimizer", "scheduler", "scaler", "rng", "config")}
    meta["weights"] = "inference" if inference_only else "full"
    return model, cfg, meta


class _NotStored(torch.nn.Module):
    """Stands in for a training-only submodule that an inference checkpoint (model.pt) leaves out:
    ``model.infer`` and ``model.inference_module()`` work; calling this raises a clear error."""

    def __init__(self, name: str, path: str) -> None:
        super().__init__()
        self.name, self.path = name, path

    def forward(self, *args: Any, **kwargs: Any) -> Any:
        raise CheckpointError(f"{self.path}: holds only the inference weights (encoder and decoder 3), not {self.name}; "
                              "load the run's last.pt for the whole training model")
