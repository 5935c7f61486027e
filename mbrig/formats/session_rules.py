"""The rules a session folder's records obey, checked wherever they are read.

* Every path in ``journal.jsonl``, ``meta.json`` or ``session.json`` is relative to the session
  folder, in POSIX form, with no ``..`` and no absolute part, and resolves (symbolic links
  followed) inside the folder: anything else is refused.
* Journal ids are non-negative integers; a capture line (``scene``, ``intrinsics``, ``stage``)
  has a ``files`` list of ``{"path": str, "sha256": str, "width"/"height": int, ...}``; a
  ``discard`` line names a kind (``of``) and an id.
* ``session.json`` is an object whose ``positions_mm`` (top level and the plan's) are lists of
  finite numbers and whose plan ``count`` is a non-negative integer.

A failure is one :class:`~mbrig.formats.errors.SessionFormatError` line naming the file (and
the journal line) and the field.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import Any

from mbrig.formats.errors import SessionFormatError

__all__ = ["CAPTURE_KINDS", "check_journal_entry", "check_session_info", "check_meta"]

CAPTURE_KINDS: tuple[str, ...] = ("scene", "intrinsics", "stage")


class _Bad(ValueError):
    """One field's problem (the caller adds where it is)."""


def _rel_path(value: Any, root: Path) -> str:
    if not isinstance(value, str) or not value.strip():
        raise _Bad(f"path {value!r} is not a file name")
    if "\x00" in value or "\\" in value:
        raise _Bad(f"path {value!r} has a NUL or backslash")
    p = PurePosixPath(value)
    if p.is_absolute() or PureWindowsPath(value).drive:
        raise _Bad(f"path {value!r} is absolute")
    if ".." in p.parts:
        raise _Bad(f"path {value!r} leaves the session folder (..)")
    base = root.resolve()
    full = (base / p).resolve()
    if full != base and base not in full.parents:
        raise _Bad(f"path {value!r} resolves outside the session folder ({full})")
    return value


def _nonneg_int(v: Any, name: str) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < 0:
        raise _Bad(f"{name} {v!r} is not a non-negative integer")
    return v


def _check_files(files: Any, root: Path) -> None:
    if not isinstance(files, list) or not files:
        raise _Bad(f"files {files!r} is not a list of files")
    for f in files:
        if not isinstance(f, Mapping):
            raise _Bad(f"files: entry {f!r} is not an object")
        _rel_path(f.get("path"), root)
        if "sha256" in f and not isinstance(f["sha256"], str):
            raise _Bad(f"files: sha256 {f['sha256']!r} is not a string")
        for key in ("width", "height"):
            if key in f:
                _nonneg_int(f[key], key)
        if "shape" in f and f["shape"] is not None and (
                not isinstance(f["shape"], list) or any(isinstance(n, bool) or not isinstance(n, int) for n in f["shape"])):
            raise _Bad(f"files: shape {f['shape']!r} is not a list of integers")


def check_journal_entry(entry: Mapping[str, Any], root: Path, where: str) -> None:
    """Raise :class:`SessionFormatError` (naming ``where``, e.g. ``journal.jsonl line 3``) when a
    parsed journal line breaks the rules of the module docstring."""
    try:
        kind = entry.get("kind")
        if not isinstance(kind, str):
            raise _Bad(f"kind {kind!r} is not a string")
        if kind in CAPTURE_KINDS:
            _nonneg_int(entry.get("id"), "id")
            _check_files(entry.get("files"), root)
        elif kind == "discard":
            _nonneg_int(entry.get("id"), "id")
            if entry.get("of") not in CAPTURE_KINDS:
                raise _Bad(f"of {entry.get('of')!r} is not one of {', '.join(CAPTURE_KINDS)}")
    except _Bad as exc:
        raise SessionFormatError(f"{where}: {exc}; fix or remove that line (`mbrig session check` lists the rest)") from None


def _positions(v: Any, name: str) -> None:
    if v is None:
        return
    if not isinstance(v, list) or any(isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x) for x in v):
        raise _Bad(f"{name} {v!r} is not a list of finite numbers (mm)")


def check_session_info(info: Any, where: str | os.PathLike[str]) -> dict[str, Any]:
    """``info`` (a parsed session.json) when it obeys the rules, else :class:`SessionFormatError`."""
    try:
        if not isinstance(info, dict):
            raise _Bad(f"expected an object, got {type(info).__name__}")
        _positions(info.get("positions_mm"), "positions_mm")
        plan = info.get("plan")
        if plan is not None:
            if not isinstance(plan, dict):
                raise _Bad(f"plan {plan!r} is not an object")
            _positions(plan.get("positions_mm"), "plan.positions_mm")
            if plan.get("count") is not None:
                _nonneg_int(plan["count"], "plan.count")
        if info.get("runs") is not None and not isinstance(info["runs"], list):
            raise _Bad("runs is not a list")
    except _Bad as exc:
        raise SessionFormatError(f"{where}: {exc}; restore it from a backup") from None
    return info


def check_meta(meta: Any, root: Path, where: str | os.PathLike[str]) -> dict[str, Any]:
    """A parsed capture meta.json when it obeys the rules (an object; each view's ``file`` a path
    inside the session), else :class:`SessionFormatError`."""
    try:
        if not isinstance(meta, dict):
            raise _Bad(f"expected an object, got {type(meta).__name__}")
        views = meta.get("views")
        if views is not None:
            if not isinstance(views, list) or not all(isinstance(v, Mapping) for v in views):
                raise _Bad("views is not a list of objects")
            for v in views:
                if v.get("file") is not None:
                    _rel_path(v["file"], root)
    except _Bad as exc:
        raise SessionFormatError(f"{where}: {exc}; re-capture that capture") from None
    return meta
