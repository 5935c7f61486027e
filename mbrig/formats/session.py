"""The session folder: the toolkit's data contract, and the small reader API others use.

Layout (see docs/capture.md for an example of every JSON file)::

    SESSION/
      session.json                     rig, plan (positions in mm), camera read-back, stage identity,
                                       software version, start time
      journal.jsonl                    one fsynced line per completed capture: the only record of
                                       what is complete
      scenes/NNNN/pos{k}.png           views, k = index into positions_mm (whatever the visit order)
      scenes/NNNN/depth{k}.npy         float32 depth in metres along the optical axis (virtual rig)
      scenes/NNNN/meta.json            per-view stage positions, settle, frames, exposure, times, SHA-256
      calib/intrinsics/NNNN.png (.json)  board moved by hand
      calib/stage/NNNN/pos{k}.png, meta.json   board fixed, views at many stage positions
      incomplete/                      captures moved aside, named with why: unfinished ones (never
                                       counted) and the first takes of redos (see session_check)

A journal line is ``{"kind": "scene"|"intrinsics"|"stage", "id": N, "files": [{"path", "sha256",
...}], ...}``; a ``{"kind": "discard", "of": KIND, "id": N}`` line retracts an earlier one (the
lab mode's redo). A torn last line (a crash mid-write) is ignored. A line that parses but breaks
the rules of :mod:`mbrig.formats.session_rules` (a path outside the session, an id that is not a
non-negative integer, ``files`` that is not a list) is refused with one line naming the file and
the line, as is a session.json or meta.json that breaks them.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import fcntl
import json
import logging
import os
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

from mbrig.fileio import append_line_fsync, atomic_write_json, fsync_dir, refuse_links_out, remove_stale_temps
from mbrig.formats.errors import SessionFormatError
from mbrig.formats.rectified import RECTIFIED_DIR, RectifiedSet
from mbrig.formats.rigfile import RIG_FILE
from mbrig.formats.session_check import CheckReport, Problem, aside_name, check_session
from mbrig.formats.session_rules import check_journal_entry, check_meta, check_session_info

__all__ = [
    "SESSION_FILE",
    "SESSION_FORMAT",
    "JOURNAL_FILE",
    "META_FILE",
    "POSITIONS_KEY",
    "SessionFolder",
    "CheckReport",
    "Problem",
    "KINDS",
    "utc_now",
]

log = logging.getLogger(__name__)

KINDS: tuple[str, ...] = ("scene", "intrinsics", "stage")
#: the session's description: rig, plan, camera read-back, stage identity, runs
SESSION_FILE = "session.json"
#: session.json's ``format`` (written by :meth:`SessionFolder.record_capture`)
SESSION_FORMAT = "mbrig-session/1"
#: one fsynced line per completed capture
JOURNAL_FILE = "journal.jsonl"
#: each capture folder's record of its views
META_FILE = "meta.json"
#: session.json's entry for the scene plan's stage positions (mm, view k at positions_mm[k])
POSITIONS_KEY = "positions_mm"
_ID_WIDTH = 4


def utc_now() -> str:
    """ISO 8601 UTC time with milliseconds, e.g. ``2026-12-13T14:41:42.123Z``."""
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3] + "Z"


class SessionFolder:
    """A session folder on disk; creating nothing until asked.

    Readers use :meth:`completed_scenes`, :meth:`scene_views`, :meth:`scene_depths`,
    :meth:`scene_meta`, :attr:`positions_mm`, :attr:`session_info`, and for the calibration
    captures :meth:`intrinsics_images`, :meth:`stage_captures`, :meth:`stage_views`,
    :meth:`stage_meta`.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        # (the journal's bytes, entries, bad line numbers, last line, completed entries by kind)
        # of the last parse: the readers (scene_views per scene, ...) then cost a read and a
        # compare, not a parse of the whole journal
        self._journal_cache: tuple[bytes, list[dict[str, Any]], list[int], int, dict[str, dict[int, dict[str, Any]]]] | None = None

    # -- paths -----------------------------------------------------------------------------
    @property
    def session_json(self) -> Path:
        return self.path / SESSION_FILE

    @property
    def journal_path(self) -> Path:
        return self.path / JOURNAL_FILE

    @property
    def rig_path(self) -> Path:
        """``SESSION/rig.json``, where calibration writes the rig by default."""
        return self.path / RIG_FILE

    @property
    def rectified_dir(self) -> Path:
        return self.path / RECTIFIED_DIR

    def rectified(self) -> RectifiedSet:
        """The session's rectified set (``SESSION/rectified/``)."""
        return RectifiedSet(self.path)

    @staticmethod
    def meta_path(directory: Path) -> Path:
        """A capture folder's ``meta.json``."""
        return Path(directory) / META_FILE

    @property
    def aside_dir(self) -> Path:
        return self.path / "incomplete"

    def rel(self, path: Path) -> str:
        return path.relative_to(self.path).as_posix()

    @staticmethod
    def id_name(i: int) -> str:
        return f"{i:0{_ID_WIDTH}d}"

    def scene_dir(self, scene: int) -> Path:
        return self.path / "scenes" / self.id_name(scene)

    def stage_dir(self, capture: int) -> Path:
        return self.path / "calib" / "stage" / self.id_name(capture)

    def intrinsics_image(self, capture: int) -> Path:
        return self.path / "calib" / "intrinsics" / f"{self.id_name(capture)}.png"

    # -- session.json ----------------------------------------------------------------------
    def exists(self) -> bool:
        return self.session_json.is_file()

    def is_journaled(self) -> bool:
        """Both session.json and journal.jsonl are there (a folder written by a capture)."""
        return self.journal_path.is_file() and self.session_json.is_file()

    @property
    def session_info(self) -> dict[str, Any]:
        """session.json as a dict; :class:`SessionFormatError` if it is missing or unreadable."""
        if self.path.exists() and not self.path.is_dir():
            raise SessionFormatError(f"{self.path}: a file, not a session folder; give the folder that holds "
                                     f"{SESSION_FILE} and journal.jsonl")
        try:
            info = json.loads(self.session_json.read_text())
        except FileNotFoundError:
            raise SessionFormatError(f"{self.path}: not a session folder (no session.json); capture into it first") from None
        except (OSError, ValueError) as exc:
            raise SessionFormatError(f"{self.session_json}: unreadable ({exc}); restore it from a backup") from None
        return check_session_info(info, self.session_json)

    @property
    def positions_mm(self) -> tuple[float, ...]:
        """The scene plan's stage positions, mm (view k was taken at positions_mm[k])."""
        positions = self.plan_positions(self.session_info)
        if positions is None:
            raise SessionFormatError(f"{self.session_json}: has no {POSITIONS_KEY} (no scenes were planned in this session)")
        return positions

    @staticmethod
    def plan_positions(info: Any) -> tuple[float, ...] | None:
        """The one reader of the scene plan's positions in a session.json dict: its top-level
        ``positions_mm``, else the ``plan``'s (folders written before the top-level entry);
        None when neither is there or empty, or not a list of numbers."""
        if not isinstance(info, dict):
            return None
        positions = info.get(POSITIONS_KEY)
        plan = info.get("plan")
        if not positions and isinstance(plan, dict):
            positions = plan.get(POSITIONS_KEY)
        if not positions or not isinstance(positions, (list, tuple)):
            return None
        try:
            return tuple(float(v) for v in positions)
        except (TypeError, ValueError):
            return None

    @staticmethod
    def positions_entry(positions_mm: Any) -> dict[str, list[float]]:
        """The one writer of the scene plan's positions: the session.json entry
        ``{"positions_mm": [...]}`` to merge into the session info."""
        return {POSITIONS_KEY: [float(p) for p in positions_mm]}

    def write_session_info(self, info: dict[str, Any]) -> None:
        self.path.mkdir(parents=True, exist_ok=True)
        atomic_write_json(self.session_json, info)

    def record_capture(self, existing: dict[str, Any] | None, *, kind: str, devices: dict[str, Any],
                       software: dict[str, str], command: str = "", moved_aside: Sequence[Path] = (),
                       run: dict[str, Any] | None = None, **entries: Any) -> dict[str, Any]:
        """The one builder of session.json, for every kind of capture (scene, intrinsics, stage):
        start it (``existing`` None) or continue it, record this capture run, and write it
        atomically; returns the info written.

        ``devices`` (``rig``, ``camera``, ``stage``; None values are skipped) are the session's as
        the first capture recorded them; a later run whose devices differ keeps its own in its run
        entry, so nothing is lost. ``software`` is the latest run's. ``entries`` (the scene plan,
        the board, ...) replace those of the same name. ``run`` adds fields to the run entry
        (``first_scene``)."""
        info = dict(existing) if existing is not None else {"format": SESSION_FORMAT, "started": utc_now()}
        entry: dict[str, Any] = {"started": utc_now(), "kind": kind, **(run or {}), "command": command,
                                 "moved_aside": [self.rel(p) for p in moved_aside]}
        for name, value in devices.items():
            if value is None:
                continue
            if name not in info:
                info[name] = value
            elif info[name] != value:
                entry[name] = value
        info["software"] = software
        info.update(entries)
        info["runs"] = [*info.get("runs", []), entry]
        self.write_session_info(info)
        return info

    # -- journal ---------------------------------------------------------------------------
    def journal(self) -> list[dict[str, Any]]:
        """The journal's valid lines in order (a torn or garbled line is skipped). The entries
        are shared with later calls (the parse is cached): read them, do not modify them."""
        return self.journal_lines()[0]

    def journal_lines(self) -> tuple[list[dict[str, Any]], list[int], int]:
        """(the valid entries in order, the numbers of the lines that are not, the number of the
        last non-empty line; 0 when the journal is empty or missing)."""
        cache = self._parsed_journal()
        return (list(cache[1]), list(cache[2]), cache[3]) if cache else ([], [], 0)

    def _parsed_journal(self) -> tuple[bytes, list[dict[str, Any]], list[int], int, dict[str, dict[int, dict[str, Any]]]] | None:
        """The journal parsed (None when missing), re-parsed only when its bytes changed."""
        try:
            data = self.journal_path.read_bytes()
        except FileNotFoundError:
            return None
        cache = self._journal_cache
        if cache is None or cache[0] != data:
            parsed = self._parse_journal(data)
            for entry, n in zip(parsed[0], parsed[3]):  # a line that parses must obey the rules
                check_journal_entry(entry, self.path, f"{self.journal_path} line {n}")
            cache = self._journal_cache = (data, *parsed[:3], {})
        return cache

    @staticmethod
    def _parse_journal(data: bytes) -> tuple[list[dict[str, Any]], list[int], int, list[int]]:
        entries: list[dict[str, Any]] = []
        numbers: list[int] = []  # the line number of each entry
        bad: list[int] = []
        last = 0
        for n, raw in enumerate(data.split(b"\n"), start=1):
            if not raw.strip():
                continue
            last = n
            try:
                entry = json.loads(raw)
                if not isinstance(entry, dict) or "kind" not in entry:
                    raise ValueError
            except ValueError:
                bad.append(n)
                continue
            entries.append(entry)
            numbers.append(n)
        return entries, bad, last, numbers

    def append_journal(self, entry: dict[str, Any]) -> None:
        """Append one entry as one fsynced line (call only once every file it names is on disk).

        A torn last line (power lost mid-write) is first ended with a newline, so the new entry
        never fuses with it."""
        try:
            with open(self.journal_path, "rb") as f:
                f.seek(0, os.SEEK_END)
                if f.tell() > 0:
                    f.seek(-1, os.SEEK_END)
                    if f.read(1) != b"\n":
                        with open(self.journal_path, "ab") as g:
                            g.write(b"\n")
        except FileNotFoundError:
            pass
        append_line_fsync(self.journal_path, json.dumps(entry, separators=(",", ":")))

    def completed_entries(self, kind: str) -> dict[int, dict[str, Any]]:
        """id -> the journal entry of each completed capture of ``kind`` (discards applied)."""
        cache = self._parsed_journal()
        if cache is None:
            return {}
        if kind not in cache[4]:
            out: dict[int, dict[str, Any]] = {}
            for e in cache[1]:
                if e.get("kind") == kind:
                    out[int(e["id"])] = e
                elif e.get("kind") == "discard" and e.get("of") == kind:
                    out.pop(int(e["id"]), None)
            cache[4][kind] = dict(sorted(out.items()))
        return dict(cache[4][kind])

    def completed(self, kind: str) -> list[int]:
        return list(self.completed_entries(kind))

    def completed_scenes(self) -> list[int]:
        """Ids of the scenes the journal lists as complete, ascending."""
        return self.completed("scene")

    def next_id(self, kind: str) -> int:
        """The id the next capture of ``kind`` gets: one after the highest completed."""
        done = self.completed(kind)
        return done[-1] + 1 if done else 0

    # -- readers ---------------------------------------------------------------------------
    def _entry(self, kind: str, i: int) -> dict[str, Any]:
        entries = self.completed_entries(kind)
        if i not in entries:
            raise SessionFormatError(f"{self.path}: {kind} {self.id_name(i)} is not in the journal (run `mbrig session check {self.path}`)")
        return entries[i]

    def _files(self, kind: str, i: int, prefix: str, suffix: str) -> list[Path]:
        files = [f["path"] for f in self._entry(kind, i)["files"]]
        picked = [p for p in files if Path(p).name.startswith(prefix) and p.endswith(suffix)]
        picked.sort(key=lambda p: int(Path(p).stem[len(prefix):]))
        return [self.path / p for p in picked]

    def scene_views(self, scene: int) -> list[Path]:
        """Paths of the views of ``scene``, index k = position k of the plan."""
        return self._files("scene", scene, "pos", ".png")

    def scene_depths(self, scene: int) -> list[Path]:
        """Ground-truth depth files of ``scene`` (virtual rig only; empty on the real rig)."""
        return self._files("scene", scene, "depth", ".npy")

    def _meta(self, directory: Path) -> dict[str, Any]:
        return check_meta(self.read_meta(directory), directory, self.meta_path(directory))

    def scene_meta(self, scene: int) -> dict[str, Any]:
        self._entry("scene", scene)
        return self._meta(self.scene_dir(scene))

    def intrinsics_images(self) -> list[Path]:
        return [self.path / e["files"][0]["path"] for e in self.completed_entries("intrinsics").values()]

    def stage_captures(self) -> list[int]:
        return self.completed("stage")

    def stage_views(self, capture: int) -> list[Path]:
        return self._files("stage", capture, "pos", ".png")

    def stage_meta(self, capture: int) -> dict[str, Any]:
        self._entry("stage", capture)
        return self._meta(self.stage_dir(capture))

    # -- a folder without a journal (copied by hand, or written by other tools) ----------------
    def unjournaled_ids(self, kind: str) -> list[int]:
        """The numbered folders of ``kind`` (scene, stage) of a folder without a journal, sorted."""
        root = (self.scene_dir(0) if kind == "scene" else self.stage_dir(0)).parent
        if not root.is_dir():
            return []
        return sorted(int(p.name) for p in root.iterdir() if p.is_dir() and p.name.isdigit())

    def unjournaled_scene(self, scene: int) -> tuple[list[Path], Path | None]:
        """(views ``posK.png`` by K, ``depth0.npy`` or None) of a scene of a folder without a journal."""
        d = self.scene_dir(scene)
        views = sorted(d.glob("pos*.png"), key=lambda p: int(p.stem[3:]) if p.stem[3:].isdigit() else 1 << 30)
        depth = d / "depth0.npy"
        return views, depth if depth.is_file() else None

    def read_meta(self, directory: Path) -> dict[str, Any]:
        """A capture folder's meta.json as it is (unchecked); SessionFormatError if unreadable."""
        path = self.meta_path(directory)
        try:
            return json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise SessionFormatError(f"{path}: missing or unreadable ({exc}); run `mbrig session check {self.path}`") from None

    # -- recovery --------------------------------------------------------------------------
    @contextlib.contextmanager
    def lock(self) -> Iterator[None]:
        """Hold the session's lock (one capture process per session folder).

        An aborted start leaves no trace: when nothing but the lock file is in the folder at the
        end (an error before session.json was written), the lock file is removed again, and the
        folder too if this call created it. A lock file this call created is removed at the end in
        any case (still held then), so a refused run leaves an existing session as it was."""
        created = not self.path.exists()
        self.path.mkdir(parents=True, exist_ok=True)
        lock_file = self.path / ".lock"
        lock_existed = lock_file.exists()
        fd = os.open(lock_file, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise SessionFormatError(f"{self.path}: another capture is running on this session; wait for it or stop it") from None
            try:
                yield
            finally:
                self._remove_empty_start(lock_file, created)
                if not lock_existed:
                    lock_file.unlink(missing_ok=True)
        finally:
            os.close(fd)

    def _remove_empty_start(self, lock_file: Path, created: bool) -> None:
        """Undo an aborted start (still holding the lock): nothing but ``.lock`` was written."""
        try:
            if [p.name for p in self.path.iterdir()] != [lock_file.name]:
                return
            lock_file.unlink()
            if created:
                self.path.rmdir()
        except OSError as exc:  # someone else's file appeared, or permissions: keep what is there
            log.debug("left %s as it is: %s", self.path, exc)

    def move_aside(self, path: Path, reason: str = "unfinished") -> Path:
        """Move a capture's folder or file into ``incomplete/`` (never deleted), naming why
        (``redo``, ``interrupted``, ``aborted``, ``unfinished``: see
        :mod:`mbrig.formats.session_check`), e.g. ``incomplete/scenes_0003.redo.2026...``."""
        stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%S%f")
        dest = self.aside_dir / aside_name(self.rel(path), reason, stamp)
        self.aside_dir.mkdir(parents=True, exist_ok=True)
        os.replace(path, dest)
        fsync_dir(self.aside_dir)
        fsync_dir(path.parent)
        log.info("moved %s aside to %s (%s)", self.rel(path), self.rel(dest), reason)
        return dest

    def recover(self) -> list[Path]:
        """Move aside every capture folder or file the journal does not list, and delete
        leftover temporary files; returns where things were moved."""
        moved: list[Path] = []
        remove_stale_temps(self.path, "session")
        done = {k: set(self.completed(k)) for k in KINDS}
        # a redo's discard is journaled before its folder moves: a crash in between leaves a
        # folder whose last journal word is that discard
        discarded = {k: {int(e["id"]) for e in self.journal() if e.get("kind") == "discard" and e.get("of") == k}
                     - done[k] for k in KINDS}
        for kind, parent, is_dir in (
            ("scene", self.path / "scenes", True),
            ("stage", self.path / "calib" / "stage", True),
            ("intrinsics", self.path / "calib" / "intrinsics", False),
        ):
            if not parent.is_dir():
                continue
            for p in sorted(parent.iterdir()):
                stem = p.name if is_dir else p.name.split(".")[0]
                if not stem.isdigit() or (p.is_dir() != is_dir):
                    continue
                if int(stem) not in done[kind]:
                    moved.append(self.move_aside(p, "redo" if int(stem) in discarded[kind] else "unfinished"))
        return moved

    def discard(self, kind: str, i: int) -> list[Path]:
        """Retract a completed capture (lab mode's redo): journal a discard, then move its
        files aside; returns where they went."""
        entry = self._entry(kind, i)
        self.append_journal({"kind": "discard", "of": kind, "id": i, "t": utc_now()})
        if kind == "intrinsics":
            image = self.intrinsics_image(i)
            targets = [image, image.with_suffix(".json")]
        else:
            targets = [(self.path / entry["files"][0]["path"]).parent]
        return [self.move_aside(p, "redo") for p in targets if p.exists()]

    # -- check -----------------------------------------------------------------------------
    def require_ok(self, use: str = "use it") -> None:
        """Refuse (:class:`SessionFormatError`, one line) a journaled session that ``mbrig session
        check`` calls NOT OK (duplicate ids, files named twice or outside their capture, missing
        files, hashes that differ); hashes only, no decoding. ``use``: what the caller was about
        to do, for the message. A folder without a journal is left to the caller."""
        if not self.is_journaled():
            return
        report = self.check(decode=False)
        if report.ok:
            return
        bad = [p for p in report.problems if p.what not in ("unjournaled", "torn")]
        more = f" and {len(bad) - 1} more" if len(bad) > 1 else ""
        raise SessionFormatError(f"{self.path}: `mbrig session check` finds it NOT OK ({bad[0].line()}{more}); "
                                 f"refusing to {use}: run `mbrig session check {self.path}` and fix what it names")

    def writes_inside(self, *paths: str | os.PathLike[str]) -> None:
        """Refuse (one line naming the link) when the session's own folders, or ``paths`` below
        it, lead out of the session through a symbolic link: call before the first byte is written."""
        own = [self.path / name for name in ("scenes", "calib", "calib/intrinsics", "calib/stage", "incomplete",
                                             RECTIFIED_DIR, SESSION_FILE, JOURNAL_FILE, RIG_FILE, ".lock")]
        refuse_links_out(self.path, [*own, *paths], "session")

    def check(self, decode: bool = True, progress: Callable[[int, int], None] | None = None) -> CheckReport:
        """Verify the folder against its journal (:func:`mbrig.formats.session_check.check_session`):
        every file present, decodable, of the recorded size and hash; unfinished captures; what
        was moved aside and why (a redo, or an interruption). ``progress(checked, total)``: after
        each file."""
        return check_session(self, decode, progress)
