"""Training data: rectified session folders, by-scene splits, colour augmentation, a torch Dataset.

The data contract (written by ``mbrig rectify``, or by :mod:`mbrig.train.virtual_sets`)::

    SESSION/rectified/NNNN/L.png R1.png R2.png   8-bit RGB, rectified; R1 small baseline, R2 wide,
                                                 both to the right of L (x_R = x_L - disp_px)
    SESSION/rectified/NNNN/depth.png             optional: uint16 millimetres of L, 0 = invalid
    SESSION/rectified/NNNN/disparity.png         or, where metric depth is unknown: L's disparity
                                                 toward R2 in px (mbrig.formats.rectified)
    SESSION/import.json                          an imported set's record: its baseline ratio
    SESSION/rig.json                             optional: "baselines_mm", "K_rect", "rect_size"
                                                 (read by mbrig.train.geometry.parse_rig)
    SESSION/session.json                         optional: the capture plan "positions_mm"

A scene is named by its key ``<session folder name>/<NNNN>``. A split file is JSON
``{"train": [...], "val": [...], "test": [...]}`` whose entries are keys, or bare ``NNNN`` ids
meaning that scene in every session given; the trainer's split.json also lists the sessions'
names in the order they were given (``"sessions"``). Entries name scenes relative to their
session: a key whose session name is none of the sessions given is matched to a session the file
does not name (a renamed or copied session; by position when several are), with one warning, so a
copied session evaluates with its run. Without a split file the scenes are split by a seed.
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from mbrig.fileio import atomic_write_json, sha256_file
from mbrig.formats.errors import RigFileError, SessionFormatError
from mbrig.formats.import_record import IMPORT_FILE, ImportRecordError, import_ratio
from mbrig.formats.rectified import RECTIFIED_DIR, VIEW_NAMES, RectifiedSet, decode_depth_mm, decode_disparity_px
from mbrig.formats.rigfile import RIG_FILE, Rig, load_rig
from mbrig.formats.session import SessionFolder
from mbrig.train.errors import DatasetError
from mbrig.train.geometry import RigInfo, rig_info_from_rig

__all__ = [
    "VIEWS",
    "SPLITS",
    "SceneRef",
    "ColorAugment",
    "RigInfo",
    "discover_scenes",
    "read_rig_info",
    "combine_rig_info",
    "load_split_file",
    "split_sessions",
    "split_is_transductive",
    "TRANSDUCTIVE_KEY",
    "SESSIONS_KEY",
    "make_split",
    "resolve_split",
    "write_split",
    "data_fingerprint",
    "read_rgb",
    "read_depth_m",
    "read_disparity_px",
    "color_augment",
    "sample_rng",
    "TripletDataset",
]

log = logging.getLogger(__name__)

VIEWS: tuple[str, ...] = VIEW_NAMES
SPLITS: tuple[str, ...] = ("train", "val", "test")
#: a split file's list of the sessions' folder names, in the order they were given
SESSIONS_KEY = "sessions"
#: a split file's ``"transductive": true``: its test scenes may also be training scenes, on purpose
TRANSDUCTIVE_KEY = "transductive"


@dataclass(frozen=True)
class SceneRef:
    """One rectified triplet on disk. ``depth`` is None when there is no ground-truth depth;
    ``disparity``: the ground-truth disparity (px toward R2) of a set without metric depth, or None."""

    session: Path
    scene_id: str
    L: Path
    R1: Path
    R2: Path
    depth: Path | None
    disparity: Path | None = None

    @property
    def key(self) -> str:
        """``<session folder name>/<NNNN>``: the name split files and logs use."""
        return f"{self.session.name}/{self.scene_id}"


# ----------------------------------------------------------------------------------- discovery

def discover_scenes(session: str | Path) -> list[SceneRef]:
    """All complete rectified triplets of one session, sorted by scene id.

    A scene folder missing one of L, R1, R2 is skipped with a warning (e.g. rectification was
    interrupted); a session with no ``rectified/`` folder or no complete scene is an error.
    """
    session = Path(session)
    rectified = RectifiedSet(session)
    rect = rectified.path
    if not session.is_dir():
        raise DatasetError(f"{session}: no such session folder (give SESSION folders holding {RECTIFIED_DIR}/)")
    if not rectified.exists():
        raise DatasetError(f"{session}: no {RECTIFIED_DIR}/ folder; run `mbrig rectify {session}` first")
    scenes: list[SceneRef] = []
    for sc in rectified.scenes():
        missing = sc.missing
        if missing:
            log.warning("%s: skipping scene, missing %s", sc.path, ", ".join(f"{m}.png" for m in missing))
            continue
        problem = sc.file_problem()  # upfront, cheap (header and end of each PNG): not when the loader reaches it
        if problem is not None:
            raise DatasetError(f"{problem}; re-run `mbrig rectify {session}` (it redoes corrupt scenes)")
        scenes.append(SceneRef(session, sc.name, sc.views["L"], sc.views["R1"], sc.views["R2"], sc.depth, sc.disparity))
    if not scenes:
        raise DatasetError(f"{rect}: no complete scene (NNNN/L.png, R1.png, R2.png); run `mbrig rectify {session}`")
    return scenes


def _read_json(path: Path) -> dict[str, Any] | None:
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DatasetError(f"{path}: not readable JSON ({exc}); restore or re-create it") from None
    return data if isinstance(data, dict) else None


_STALE_WARNED: set[str] = set()  # sessions already warned about a rig.json newer than their rectification


def read_rig_info(session: str | Path) -> RigInfo:
    """Baselines and rectified intrinsics of a session folder.

    Reads ``SESSION/rig.json`` and ``SESSION/session.json`` through their owners
    (:func:`mbrig.formats.rigfile.load_rig`, :attr:`SessionFolder.session_info`; an unreadable
    one is a DatasetError) and hands them to :func:`mbrig.train.geometry.rig_info_from_rig`:
    rig.json's ``baselines_mm``, ``K_rect``, ``rect_size``; else the capture plan
    ``positions_mm`` of session.json for the baselines (noted as the source); else None.
    Warns (once per session) when rig.json changed after ``mbrig rectify`` ran.
    """
    session = Path(session)
    folder = SessionFolder(session)
    rig_path = folder.rig_path
    try:
        rig = load_rig(rig_path, require_camera=False) if rig_path.is_file() else Rig()
        stamp = folder.rectified().read_stamp() or {}
        if (rig_path.is_file() and stamp.get("rig_sha256") and str(session) not in _STALE_WARNED
                and stamp["rig_sha256"] != sha256_file(rig_path)):
            _STALE_WARNED.add(str(session))
            log.warning("%s: " + RIG_FILE + " changed since `mbrig rectify` ran: the rectified views are from the old "
                        "calibration; run `mbrig rectify %s` again", session, session)
        info = rig_info_from_rig(rig, None, str(rig_path))
        if info.baselines_mm is None and folder.session_json.is_file():  # only then does the capture plan matter
            info = rig_info_from_rig(rig, folder.session_info, str(rig_path))
        ratio = import_ratio(session) if info.baselines_mm is None else None
        if ratio is not None:  # an imported set: its steps' ratio, no baselines in mm
            info = replace(info, ratio=ratio, source=f"{IMPORT_FILE} steps")
    except (RigFileError, SessionFormatError, ImportRecordError) as exc:
        raise DatasetError(str(exc)) from None
    return info


def combine_rig_info(infos: Sequence[RigInfo], tolerance: float = 0.02) -> RigInfo:
    """One RigInfo for several sessions: they must agree on baselines and on the rectified focal
    length as a fraction of the width (fx / w, what turns the network's disparity into depth),
    each within ``tolerance`` (relative); a DatasetError names both otherwise.

    Sessions without baselines (or without K_rect) are left out of that check; the first session's
    K_rect and size are kept.
    """
    known = [i for i in infos if i.baselines_mm is not None]
    if not known:
        ratios = [i for i in infos if i.ratio is not None]
        for other in ratios[1:]:
            if abs(other.ratio - ratios[0].ratio) > tolerance * max(other.ratio, ratios[0].ratio):  # type: ignore[operator]
                raise DatasetError(f"sets disagree on the baseline ratio ({ratios[0].ratio:g} vs {other.ratio:g}, "
                                   f"{ratios[0].source}); train sets of one ratio together")
        return infos[0] if infos else RigInfo.of()
    ref = known[0]
    for other in known[1:]:
        for a, b in zip(ref.baselines_mm, other.baselines_mm):
            if abs(a - b) > tolerance * max(a, b):
                raise DatasetError(
                    f"sessions disagree on baselines ({ref.baselines_mm} vs {other.baselines_mm} mm); "
                    "train sessions of one rig configuration together")
    scaled = [(i, i.focal_px / i.rect_size[0]) for i in infos if i.focal_px is not None and i.rect_size]
    for other, f in scaled[1:]:
        f0 = scaled[0][1]
        if abs(f - f0) > tolerance * max(f, f0):
            raise DatasetError(
                f"sessions disagree on the rectified focal length: fx/width {f0:.4f} ({scaled[0][0].source}) vs "
                f"{f:.4f} ({other.source}); train sessions of one rig configuration together")
    first_k = next((i for i in infos if i.focal_px is not None), ref)
    return RigInfo.of(ref.baselines_mm, first_k.K_rect, first_k.rect_size, ref.source, first_k.fx_px)


# ----------------------------------------------------------------------------------- splits

def load_split_file(path: str | Path) -> dict[str, list[str]]:
    """Read a split file: JSON {"train": [...], "val": [...], "test": [...]} (missing lists = empty)."""
    path = Path(path)
    data = _read_json(path)
    if data is None:
        raise DatasetError(f"{path}: no such split file (JSON {{\"train\": [...], \"val\": [...], \"test\": [...]}})")
    unknown = set(data) - set(SPLITS) - {SESSIONS_KEY, TRANSDUCTIVE_KEY}
    if unknown:
        raise DatasetError(f"{path}: unknown split names {sorted(unknown)}; use train, val, test")
    if not isinstance(data.get(TRANSDUCTIVE_KEY, False), bool):
        raise DatasetError(f"{path}: \"{TRANSDUCTIVE_KEY}\" must be true or false")
    names = data.get(SESSIONS_KEY, [])
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise DatasetError(f"{path}: \"{SESSIONS_KEY}\" must be a list of session folder names")
    out: dict[str, list[str]] = {}
    for name in SPLITS:
        ids = data.get(name, [])
        if not isinstance(ids, list) or not all(isinstance(i, str) for i in ids):
            raise DatasetError(f"{path}: \"{name}\" must be a list of scene ids (strings such as \"0007\" or \"SESSION/0007\")")
        out[name] = ids
    return out


def split_is_transductive(path: str | Path | None) -> bool:
    """Whether a split file asks for a transductive split (``"transductive": true``: a scene may be
    in train and test both, to measure fitting rather than generalisation; never in val too)."""
    data = _read_json(Path(path)) if path is not None else None
    return bool(data and data.get(TRANSDUCTIVE_KEY) is True)


def split_sessions(path: str | Path) -> list[str]:
    """The session names a split file records (``"sessions"``, in --data order); [] when none."""
    data = _read_json(Path(path)) or {}
    names = data.get(SESSIONS_KEY, [])
    return [n for n in names if isinstance(n, str)] if isinstance(names, list) else []


_RENAME_WARNED: set[tuple[str, str, str]] = set()  # (split file, old name, new name) already said


def _renamed_sessions(ids: dict[str, list[str]], recorded: Sequence[str], scenes: Sequence[SceneRef],
                      split_file: str | Path) -> dict[str, str]:
    """{session name in the split file: a given session's name} for the sessions the file names
    that none of the given sessions is (renamed or copied), matched to the given sessions the file
    does not name: the one to the one, or by position when the file records the sessions' order."""
    given = list(dict.fromkeys(s.session.name for s in scenes))
    named = list(dict.fromkeys([*recorded, *(e.split("/", 1)[0] for n in SPLITS for e in ids[n] if "/" in e)]))
    missing = [n for n in named if n not in given and any(e.startswith(n + "/") for k in SPLITS for e in ids[k])]
    free = [g for g in given if g not in named]
    if not missing or len(missing) != len(free) or (len(missing) > 1 and not recorded):
        return {}
    if recorded:  # both in the order the sessions were given
        missing = [n for n in recorded if n in missing]
    mapping = dict(zip(missing, free))
    for old, new in mapping.items():
        if (str(split_file), old, new) in _RENAME_WARNED:
            continue
        _RENAME_WARNED.add((str(split_file), old, new))
        log.warning("%s: session %r is none of the sessions given; its scenes are taken from %r (renamed or copied)",
                    split_file, old, new)
    return mapping


def _hash_unit(seed: int, key: str) -> str:
    return hashlib.sha256(f"{seed}:{key}".encode()).hexdigest()


def make_split(scenes: Sequence[SceneRef], seed: int = 0, val_fraction: float = 0.1,
               test_fraction: float = 0.1) -> dict[str, list[SceneRef]]:
    """Split scenes by a seed: scenes ordered by a hash of (seed, key); the first ``test_fraction``
    go to test, the next ``val_fraction`` to val, the rest to train. Each split gets at least one
    scene when its fraction is > 0 and at least three scenes exist; train always keeps one."""
    order = sorted(scenes, key=lambda s: _hash_unit(seed, s.key))
    n = len(order)
    n_test = round(n * test_fraction)
    n_val = round(n * val_fraction)
    if n >= 3:
        n_test = max(n_test, 1 if test_fraction > 0 else 0)
        n_val = max(n_val, 1 if val_fraction > 0 else 0)
    while n_test + n_val >= n and (n_test or n_val):
        if n_val >= n_test and n_val:
            n_val -= 1
        else:
            n_test -= 1
    split = {"test": order[:n_test], "val": order[n_test:n_test + n_val], "train": order[n_test + n_val:]}
    return {k: sorted(v, key=lambda s: s.key) for k, v in split.items()}


def resolve_split(scenes: Sequence[SceneRef], split_file: str | Path | None = None, seed: int = 0,
                  val_fraction: float = 0.1, test_fraction: float = 0.1) -> dict[str, list[SceneRef]]:
    """The train/val/test scenes: from a split file when given, else :func:`make_split`.

    A split-file entry that names no scene is an error (a typo would silently shrink a split); a
    scene in two splits is an error, except in train and test of a file that says
    ``"transductive": true``; scenes the file does not name are left out (with a note).
    """
    if split_file is None:
        return make_split(scenes, seed, val_fraction, test_fraction)
    ids = load_split_file(split_file)
    renamed = _renamed_sessions(ids, split_sessions(split_file), scenes, split_file)
    if renamed:
        ids = {name: [_renamed_key(e, renamed) for e in entries] for name, entries in ids.items()}
    by_key = {s.key: s for s in scenes}
    by_id: dict[str, list[SceneRef]] = {}
    for s in scenes:
        by_id.setdefault(s.scene_id, []).append(s)
    both_ok = {"train", "test"} if split_is_transductive(split_file) else set()
    out: dict[str, list[SceneRef]] = {}
    seen: dict[str, str] = {}
    for name in SPLITS:
        chosen: dict[str, SceneRef] = {}
        for entry in ids[name]:
            found = [by_key[entry]] if entry in by_key else by_id.get(entry, [])
            if not found:
                raise DatasetError(f"{split_file}: {name} scene {entry!r} is in none of the sessions given")
            for s in found:
                if s.key in seen and seen[s.key] != name and {seen[s.key], name} != both_ok:
                    more = "" if both_ok else " (to test on training scenes on purpose, add \"transductive\": true)"
                    raise DatasetError(f"{split_file}: scene {s.key} is in both {seen[s.key]} and {name}{more}")
                seen.setdefault(s.key, name)
                chosen[s.key] = s
        out[name] = sorted(chosen.values(), key=lambda s: s.key)
    left = len(scenes) - len(seen)
    if left:
        log.info("%s: %d scene(s) named in no split are not used", split_file, left)
    return out


def _renamed_key(entry: str, renamed: dict[str, str]) -> str:
    session, sep, scene = entry.partition("/")
    return f"{renamed[session]}/{scene}" if sep and session in renamed else entry


def write_split(path: str | Path, split: dict[str, list[SceneRef]], sessions: Sequence[str | Path] | None = None) -> Path:
    """Write a split as a split file (keys, and ``sessions``: the session names in the order
    given, when known), atomically; :func:`load_split_file` reads it back."""
    out: dict[str, Any] = {name: [s.key for s in split.get(name, [])] for name in SPLITS}
    if set(out["train"]) & set(out["test"]):
        out[TRANSDUCTIVE_KEY] = True
    if sessions:
        out[SESSIONS_KEY] = [Path(d).resolve().name for d in sessions]
    return atomic_write_json(path, out)


def data_fingerprint(scenes: Sequence[SceneRef]) -> str:
    """SHA-256 over the scene keys and the byte sizes of their views (not their contents: fast on
    thousands of scenes, and enough to notice a different or re-rectified set on resume)."""
    h = hashlib.sha256()
    for s in sorted(scenes, key=lambda s: s.key):
        sizes = [p.stat().st_size for p in (s.L, s.R1, s.R2)]
        h.update(f"{s.key}:{sizes}\n".encode())
    return h.hexdigest()


# ----------------------------------------------------------------------------------- reading

def read_rgb(path: str | Path, hint: str = "re-run `mbrig rectify` for its session") -> np.ndarray:
    """An 8-bit image as (H, W, 3) uint8 RGB; a missing or undecodable file is a DatasetError that
    ends with ``hint`` (what to do)."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise DatasetError(f"{path}: missing or not a decodable image; {hint}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_disparity_px(path: str | Path) -> np.ndarray:
    """A disparity PNG (:mod:`mbrig.formats.rectified`) as (H, W) float32 px toward R2, 0 where unknown."""
    d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if d is None or d.ndim != 2 or d.dtype != np.uint16:
        raise DatasetError(f"{path}: not a single-channel uint16 disparity PNG (px x 64, 0 = unknown); re-import the set")
    return decode_disparity_px(d)


def read_depth_m(path: str | Path) -> np.ndarray:
    """A uint16 millimetre depth PNG as (H, W) float32 metres, 0 where invalid."""
    d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if d is None or d.ndim != 2 or d.dtype != np.uint16:
        raise DatasetError(f"{path}: not a single-channel uint16 depth PNG (millimetres, 0 = invalid)")
    return decode_depth_mm(d)


def sample_rng(seed: int, epoch: int, index: int) -> np.random.Generator:
    """The random generator of one sample in one epoch: the same draws in any worker, after resume."""
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, int(epoch), int(index)])


def color_augment(images: Sequence[np.ndarray], rng: np.random.Generator, prob: float = 0.5,
                  gamma_range: tuple[float, float] = (0.8, 1.2),
                  brightness_range: tuple[float, float] = (0.5, 2.0),
                  color_range: tuple[float, float] = (0.8, 1.2)) -> tuple[list[np.ndarray], dict[str, Any]]:
    """Monodepth's colour augmentation, one draw shared by all views (no flips).

    images: (H, W, 3) float32 in [0, 1]. With probability ``prob``: x ** gamma, then x * brightness,
    then x * colour[c] per channel, clipped to [0, 1]. Returns the images and the draw (for logs).
    """
    u = rng.random()
    gamma = rng.uniform(*gamma_range)
    brightness = rng.uniform(*brightness_range)
    colors = rng.uniform(*color_range, size=3)
    if u >= prob:
        return list(images), {"applied": False}
    scale = (brightness * colors).astype(np.float32)
    out = [np.clip(np.power(img, np.float32(gamma)) * scale, 0.0, 1.0) for img in images]
    return out, {"applied": True, "gamma": float(gamma), "brightness": float(brightness), "colors": colors.tolist()}


def _resize(img: np.ndarray, width: int, height: int, nearest: bool = False) -> np.ndarray:
    if img.shape[1] == width and img.shape[0] == height:
        return img
    interp = cv2.INTER_NEAREST if nearest else cv2.INTER_AREA
    return cv2.resize(img, (width, height), interpolation=interp)


@dataclass(frozen=True)
class ColorAugment:
    """The colour augmentation of :func:`color_augment`: with probability ``prob``, a gamma, a
    brightness and a per-channel colour factor drawn uniformly from their ranges (the paper's
    values: DataConfig's defaults)."""

    prob: float = 0.5
    gamma_range: tuple[float, float] = (0.8, 1.2)
    brightness_range: tuple[float, float] = (0.5, 2.0)
    color_range: tuple[float, float] = (0.8, 1.2)


class TripletDataset(Dataset):
    """Rectified triplets as training samples.

    Item ``i``: {"L", "R1", "R2": (3, H, W) float32 in [0, 1], RGB, resized to (height, width) by
    area averaging (disparity as a fraction of width is unchanged by resizing); "index": int;
    "depth": (1, H, W) float32 metres, 0 = invalid (only with ``with_depth`` and when every scene
    has ground truth)}. Colour augmentation (when ``augment``) draws from
    :func:`sample_rng` (seed, epoch, index); set :attr:`epoch` before each epoch's iterator.
    """

    def __init__(self, scenes: Sequence[SceneRef], height: int, width: int, *, augment: bool = False,
                 seed: int = 0, color: ColorAugment = ColorAugment(), with_depth: bool = False) -> None:
        if not scenes:
            raise DatasetError("no scenes to train on (an empty split?); check --data and --split")
        self.scenes = list(scenes)
        self.height, self.width = int(height), int(width)
        self.augment = augment
        self.seed = int(seed)
        self.epoch = 0
        self.aug = dict(prob=color.prob, gamma_range=color.gamma_range, brightness_range=color.brightness_range,
                        color_range=color.color_range)
        self.with_depth = with_depth and all(s.depth is not None for s in self.scenes)

    @classmethod
    def from_config(cls, scenes: Sequence[SceneRef], data_cfg: Any, *, augment: bool, seed: int,
                    with_depth: bool = False) -> "TripletDataset":
        """Build from a :class:`~mbrig.train.train_config.DataConfig`."""
        color = ColorAugment(data_cfg.color_aug_prob, data_cfg.gamma_range, data_cfg.brightness_range,
                             data_cfg.color_range)
        return cls(scenes, data_cfg.height, data_cfg.width, augment=augment, seed=seed, color=color,
                   with_depth=with_depth)

    def __len__(self) -> int:
        return len(self.scenes)

    def __getitem__(self, index: int) -> dict[str, Any]:
        s = self.scenes[index]
        raw = [read_rgb(p) for p in (s.L, s.R1, s.R2)]
        if not raw[0].shape == raw[1].shape == raw[2].shape:  # checked before resizing, which would hide it
            sizes = ", ".join(f"{r.shape[1]}x{r.shape[0]}" for r in raw)
            raise DatasetError(f"{s.L.parent}: L, R1 and R2 differ in size ({sizes} px); re-run `mbrig rectify {s.session}`")
        views = [_resize(img, self.width, self.height).astype(np.float32) * np.float32(1 / 255) for img in raw]
        if self.augment:
            views, _ = color_augment(views, sample_rng(self.seed, self.epoch, index), **self.aug)
        item: dict[str, Any] = {v: torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1)))
                                for v, img in zip(VIEWS, views)}
        item["index"] = index
        if self.with_depth:
            depth = _resize(read_depth_m(s.depth), self.width, self.height, nearest=True)
            item["depth"] = torch.from_numpy(depth)[None]
        return item
