"""Files that are never half-written: temporary name in the same folder, fsync, rename.

All writers here leave either the old file or the complete new one, even after power loss
(the folder is fsynced after the rename where the OS allows it).

Every temporary file mbrig writes has a recognisable name, ``.NAME.mbrig-XXXXXXXX.tmp`` next to
``NAME`` (:func:`temp_name_pattern`). A ``kill -9`` mid-write leaves one behind: capture
``--resume``, a rectify rerun and a training resume or restart remove the stale ones
(:func:`remove_stale_temps`), and ``mbrig session check`` reports them (:func:`find_stale_temps`).
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import os
import re
import shutil
import tempfile
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from mbrig.errors import UsageError

try:
    import tomllib  # type: ignore[import-not-found]
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]

# mkstemp creates files 0600; finished files get the ordinary 0666 & ~umask instead (read once
# here, since reading the umask means setting it).
_UMASK = os.umask(0o022)
os.umask(_UMASK)
_FILE_MODE = 0o666 & ~_UMASK

log = logging.getLogger(__name__)

#: the mark in every temporary file's name: ``.NAME.mbrig-XXXXXXXX.tmp``
TEMP_MARK = ".mbrig-"
_TEMP_RE = re.compile(r"^\..+\.mbrig-[A-Za-z0-9_]+\.tmp$")

__all__ = [
    "atomic_write_bytes",
    "atomic_write_text",
    "atomic_write_json",
    "atomic_write_image",
    "atomic_write_npy",
    "append_line_fsync",
    "fsync_dir",
    "TEMP_MARK",
    "is_temp_name",
    "find_stale_temps",
    "remove_stale_temps",
    "sha256_bytes",
    "sha256_file",
    "parse_toml_or_json",
    "link_leading_out",
    "refuse_links_out",
]


def fsync_dir(path: str | os.PathLike[str]) -> None:
    """fsync a folder so a rename inside it survives power loss (no-op where unsupported)."""
    try:
        fd = os.open(os.fspath(path), os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file, fsync and rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}{TEMP_MARK}", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            os.fchmod(f.fileno(), _FILE_MODE)
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    fsync_dir(path.parent)
    return path


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Write UTF-8 text atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike[str], obj: Any, indent: int = 2) -> Path:
    """Write ``obj`` as JSON atomically (sorted keys are not forced: order is kept)."""
    return atomic_write_text(path, json.dumps(obj, indent=indent, default=_json_default) + "\n")


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def atomic_write_image(path: str | os.PathLike[str], image: np.ndarray, params: list[int] | None = None) -> str:
    """Encode ``image`` (OpenCV BGR/gray order) by the file's extension and write it atomically.

    Returns the SHA-256 hex digest of the bytes written, so callers can record it.
    """

    path = Path(path)
    try:
        ok, buf = cv2.imencode(path.suffix or ".png", image, params or [])
    except cv2.error:
        ok = False
    if not ok:
        raise OSError(f"{path}: OpenCV could not encode a {image.shape} {image.dtype} image as {path.suffix}")
    data = buf.tobytes()
    atomic_write_bytes(path, data)
    return sha256_bytes(data)


def atomic_write_npy(path: str | os.PathLike[str], array: np.ndarray) -> Path:
    """Write a .npy file atomically."""

    bio = io.BytesIO()
    np.save(bio, np.ascontiguousarray(array), allow_pickle=False)
    return atomic_write_bytes(path, bio.getvalue())


def append_line_fsync(path: str | os.PathLike[str], line: str) -> None:
    """Append one line (a newline is added) and fsync before returning.

    Used for journals: a line is either wholly there or, after a crash mid-write, a torn
    last line that readers must ignore (they parse line by line and skip a line that does
    not parse and has no trailing newline).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if "\n" in line:
        raise ValueError("a journal line must not contain a newline")
    existed = path.exists()
    with open(path, "ab") as f:
        f.write(line.encode("utf-8") + b"\n")
        f.flush()
        os.fsync(f.fileno())
    if not existed:
        fsync_dir(path.parent)


def is_temp_name(name: str) -> bool:
    """True for the name of a temporary file an atomic writer of mbrig's made."""
    return _TEMP_RE.match(name) is not None


def find_stale_temps(root: str | os.PathLike[str]) -> list[Path]:
    """mbrig's temporary files anywhere below ``root`` (what a kill mid-write leaves), sorted."""
    root = Path(root)
    if not root.is_dir():
        return []
    found: list[Path] = []
    for dirpath, dirs, files in os.walk(root):
        found += [Path(dirpath) / f for f in files if is_temp_name(f)]
        found += [Path(dirpath) / d for d in dirs if is_temp_name(d)]  # a folder being written whole
        dirs[:] = [d for d in dirs if not is_temp_name(d)]
    return sorted(found)


def remove_stale_temps(root: str | os.PathLike[str], what: str = "") -> list[Path]:
    """Delete mbrig's stale temporary files below ``root`` (call only while no other mbrig
    process writes there: a resume or rerun holding the folder) and say so in one log line
    (WARNING) when there were any. ``what``: the folder's role in that line (e.g. "session")."""
    removed: list[Path] = []
    size = 0
    for p in find_stale_temps(root):
        try:
            if p.is_dir() and not p.is_symlink():
                size += sum(f.stat().st_size for f in p.rglob("*") if f.is_file())
                shutil.rmtree(p)
            else:
                size += p.stat().st_size
                p.unlink()
            removed.append(p)
        except OSError as exc:  # gone already, or not ours to delete: leave it
            log.debug("could not remove %s: %s", p, exc)
    if removed:
        log.warning("%s: removed %d stale temporary file(s) (%s) left by an interrupted run",
                    f"{what} {root}".strip(), len(removed), _human(size))
    return removed


def _human(n: int) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1024 or unit == "GB":
            return f"{n} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024  # type: ignore[assignment]
    return f"{n} B"


def sha256_bytes(data: bytes) -> str:
    """SHA-256 hex digest of bytes."""
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: str | os.PathLike[str]) -> str:
    """SHA-256 hex digest of a file, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def parse_toml_or_json(text: str, path: str | os.PathLike[str]) -> Any:
    """Parse a small config file's text: JSON for a ``.json`` file, else TOML.

    Raises ``json.JSONDecodeError`` or ``tomllib.TOMLDecodeError`` (both ``ValueError``); callers
    turn them into their package's one-line error naming the file.
    """
    if Path(path).suffix.lower() == ".json":
        return json.loads(text)
    return tomllib.loads(text)


def link_leading_out(root: str | os.PathLike[str], path: str | os.PathLike[str]) -> tuple[Path, Path] | None:
    """``(the link, where it leads)`` for the first part of ``path`` below ``root`` that is a
    symbolic link resolving outside ``root`` (or ``(path, path)`` for a path that is not below
    ``root`` at all); None when writing ``path`` stays inside ``root``. ``path`` need not exist."""
    base = Path(root).resolve()
    full = Path(os.path.abspath(path))
    rel = Path(os.path.relpath(full, os.path.abspath(root)))
    if rel.parts[:1] == ("..",) or rel.is_absolute():
        return full, full
    cur = Path(root)
    for part in rel.parts:
        cur = cur / part
        if cur.is_symlink():
            target = cur.resolve()
            if target != base and base not in target.parents:
                return cur, target
    return None


def refuse_links_out(root: str | os.PathLike[str], paths: "Any", what: str = "") -> None:
    """Before anything is written: refuse (:class:`~mbrig.errors.UsageError`, one line naming the
    link) when any of ``paths`` (output paths below ``root``) would be written outside ``root``
    through a symbolic link. ``what``: ``root``'s role in the message (``session``, ``run``)."""
    for path in paths:
        found = link_leading_out(root, path)
        if found is not None:
            link, target = found
            role = f"the {what} " if what else ""
            if link == target:
                raise UsageError(f"{link}: outside {role}{root}; mbrig writes only inside it")
            raise UsageError(f"{link} is a symbolic link to {target}, outside {role}{root}: mbrig writes only inside "
                             f"{root}; remove the link (or replace it with a folder of its own)")
