"""``mbrig session check``: a session folder verified against its journal.

Every file the journal lists is checked (present, SHA-256 as recorded, images decodable and of
the recorded size, depth maps of the recorded shape, JSON parseable). What lies in
``incomplete/`` is told apart by why it was moved there, which the session folder writes into
each name (``scenes_0003.redo.20261213T150200123456``; see :data:`ASIDE_REASONS`):

* ``redo``: the lab mode's ``r`` (intended): the first take of a capture that was then
  captured again;
* ``interrupted`` (Ctrl-C or SIGTERM), ``aborted`` (a stage, camera or disk error) and
  ``unfinished`` (found unfinished on ``--resume``: a crash, ``kill -9`` or power loss): real
  interruptions.

The report's :attr:`CheckReport.status` (and the command's exit code) is ``ok`` (0) when every
journaled capture is intact and nothing is left unfinished (redos, and interruptions whose
capture was taken again on resume, are listed but fine); ``interrupted`` (3) when the journaled
captures are intact but an interruption left a capture that was not taken again (an
unfinished folder, a capture moved aside and not captured since, a torn last journal line, or
fewer scenes than the plan's ``--count``): ``--resume`` finishes it; ``damaged`` (1) when a
journaled file is missing or corrupt.
"""

from __future__ import annotations

import io
import json
import re
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from mbrig.fileio import find_stale_temps, sha256_bytes, sha256_file

if TYPE_CHECKING:
    from mbrig.formats.session import SessionFolder

__all__ = [
    "ASIDE_REASONS",
    "AsideEntry",
    "CheckReport",
    "EXIT_CODES",
    "Problem",
    "aside_name",
    "check_session",
    "parse_aside_name",
]

#: Why a capture was moved into ``incomplete/`` (the word in its name there).
ASIDE_REASONS: tuple[str, ...] = ("redo", "interrupted", "aborted", "unfinished")
#: status -> exit code of ``mbrig session check``.
EXIT_CODES: dict[str, int] = {"ok": 0, "damaged": 1, "interrupted": 3}

_CAUSE = {
    "redo": "redo (r)",
    "interrupted": "Ctrl-C or SIGTERM",
    "aborted": "stage, camera or disk error",
    "unfinished": "crash, kill or power loss",
    None: "cause not recorded",
}
_PREFIX_KIND = {"scenes": "scene", "calib_stage": "stage", "calib_intrinsics": "intrinsics"}
_ASIDE_RE = re.compile(r"^(scenes|calib_stage|calib_intrinsics)_(\d+)((?:\.png|\.json)?)"
                       r"(?:\.(redo|interrupted|aborted|unfinished))?\.(\d{8}T\d+)$")
_NAMES = {"scene": "scenes", "intrinsics": "intrinsics frames", "stage": "stage-calibration poses"}


def aside_name(rel: str, reason: str, stamp: str) -> str:
    """The name under ``incomplete/`` of the capture folder or file at ``rel`` moved aside
    for ``reason`` at ``stamp`` (e.g. ``scenes/0003`` -> ``scenes_0003.redo.2026...``)."""
    if reason not in ASIDE_REASONS:
        raise ValueError(f"reason {reason!r} is not one of {', '.join(ASIDE_REASONS)}")
    return f"{rel.replace('/', '_')}.{reason}.{stamp}"


def parse_aside_name(name: str) -> tuple[str, int, str, str | None] | None:
    """``(kind, id, suffix, reason)`` of a name :func:`aside_name` wrote (``reason`` None for
    names written before reasons were recorded); None for anything else."""
    m = _ASIDE_RE.match(name)
    if m is None:
        return None
    return _PREFIX_KIND[m.group(1)], int(m.group(2)), m.group(3), m.group(4)


@dataclass(frozen=True)
class Problem:
    """One thing ``check`` found wrong: ``what`` is ``missing``, ``corrupt``, ``size``, ``hash``,
    ``unjournaled``, ``duplicate`` (an id journaled twice), ``named twice`` (a file two captures
    list), ``misplaced`` (a capture listing a file outside its own folder) or ``torn``."""

    kind: str
    id: int | None
    path: str
    what: str
    detail: str = ""

    def line(self) -> str:
        who = f"{self.kind} {self.id:04d}" if self.id is not None else self.kind
        return f"{who}: {self.path}: {self.what}" + (f" ({self.detail})" if self.detail else "")


@dataclass(frozen=True)
class AsideEntry:
    """A capture in ``incomplete/``: why it is there and whether its id was captured again."""

    name: str
    kind: str
    id: int
    reason: str | None  # one of ASIDE_REASONS; None: an older session that did not record it
    captured_again: bool

    @property
    def intended(self) -> bool:
        """A redo (the lab mode's ``r``), not an interruption."""
        return self.reason == "redo"

    def label(self) -> str:
        return f"{self.kind} {self.id:04d}" + ("" if self.intended else f" ({_CAUSE[self.reason]})")


@dataclass
class CheckReport:
    """What :func:`check_session` found."""

    session: Path
    completed: dict[str, list[int]] = field(default_factory=dict)
    files_checked: int = 0
    problems: list[Problem] = field(default_factory=list)
    aside: list[str] = field(default_factory=list)  # every name under incomplete/
    aside_entries: list[AsideEntry] = field(default_factory=list)
    unfinished: list[str] = field(default_factory=list)  # what an interruption left to capture
    stale_temps: list[str] = field(default_factory=list)  # temporary files a killed write left

    @property
    def ok(self) -> bool:
        """True when every journaled capture is intact (unfinished captures and a torn journal
        line from a crash are reported, but lose nothing that was counted)."""
        return not [p for p in self.problems if p.what not in ("unjournaled", "torn")]

    @property
    def redos(self) -> list[AsideEntry]:
        return [e for e in self.aside_entries if e.intended]

    @property
    def interruptions(self) -> list[AsideEntry]:
        return [e for e in self.aside_entries if not e.intended]

    @property
    def status(self) -> str:
        """``ok``, ``interrupted`` (intact, but a capture was left unfinished) or ``damaged``."""
        if not self.ok:
            return "damaged"
        return "interrupted" if self.unfinished else "ok"

    @property
    def exit_code(self) -> int:
        return EXIT_CODES[self.status]

    @property
    def bad_ids(self) -> dict[str, list[int]]:
        out: dict[str, set[int]] = {}
        for p in self.problems:
            if p.id is not None and p.what in ("missing", "corrupt", "size", "hash"):
                out.setdefault(p.kind, set()).add(p.id)
        return {k: sorted(v) for k, v in out.items()}

    def lines(self) -> list[str]:
        """The report as a user reads it, ending with what to do and the status."""
        counts = ", ".join(f"{len(v)} {_NAMES.get(k, k)}" for k, v in self.completed.items() if v) or "nothing"
        out = [f"{self.session}: journal lists {counts}; {self.files_checked} files checked"]
        out += ["  " + p.line() for p in self.problems]
        if self.redos:
            out.append("  redone with r (intended; the first takes are kept in incomplete/): "
                       + _labels(self.redos))
        again = [e for e in self.interruptions if e.captured_again]
        if again:
            out.append("  interrupted, then captured again on resume: " + _labels(again))
        lost = [e for e in self.interruptions if not e.captured_again]
        if lost:
            out.append("  interrupted, not captured again: " + _labels(lost))
        others = sum(1 for n in self.aside if parse_aside_name(n) is None)
        if others:
            out.append(f"  {others} other item(s) in incomplete/ (not moved there by mbrig)")
        for kind, ids in self.bad_ids.items():
            out.append(f"  re-capture {kind}s {', '.join(f'{i:04d}' for i in ids)}: their files are missing or corrupt")
        if any(p.what in _JOURNAL_FAULTS for p in self.problems):
            out.append(f"  the journal names a capture twice or lists files of another capture (edited or merged by "
                       f"hand?): restore {_journal_name()} from a backup, or remove the wrong lines")
        if any(p.what == "torn" for p in self.problems):
            out.append("  a torn journal line (power lost while it was written) is ignored: that capture was not counted")
        if any(p.what == "unjournaled" for p in self.problems):
            out.append("  folders not in the journal are unfinished captures: `mbrig capture ... --resume` moves them aside and goes on")
        if self.stale_temps:
            shown = ", ".join(self.stale_temps[:4]) + (f" and {len(self.stale_temps) - 4} more" if len(self.stale_temps) > 4 else "")
            out.append(f"  {len(self.stale_temps)} stale temporary file(s) left by an interrupted write: {shown} "
                       "(harmless; the next --resume or rerun removes them)")
        if self.unfinished:
            out.append("  the session was interrupted: " + "; ".join(self.unfinished)
                       + ": run the same `mbrig capture ...` with --resume to finish it")
        out.append({"ok": "OK", "interrupted": "INTERRUPTED", "damaged": "NOT OK"}[self.status])
        return out

    def to_json(self) -> dict[str, Any]:
        return {
            "session": str(self.session),
            "ok": self.ok,
            "status": self.status,
            "exit_code": self.exit_code,
            "completed": self.completed,
            "files_checked": self.files_checked,
            "problems": [asdict(p) for p in self.problems],
            "aside": self.aside,
            "redone": [asdict(e) for e in self.redos],
            "interrupted": [asdict(e) for e in self.interruptions],
            "unfinished": self.unfinished,
            "stale_temps": self.stale_temps,
        }


#: Problems of the journal itself (not of a file it lists).
_JOURNAL_FAULTS: tuple[str, ...] = ("duplicate", "named twice", "misplaced")
#: Where each kind's files lie: (folder, whether the capture is a folder NNNN or files NNNN.*).
_HOMES: dict[str, tuple[str, bool]] = {"scene": ("scenes", True), "stage": ("calib/stage", True),
                                       "intrinsics": ("calib/intrinsics", False)}


def _journal_name() -> str:
    from mbrig.formats.session import JOURNAL_FILE  # session.py imports this module: no import cycle at load

    return JOURNAL_FILE


def _misplaced(kind: str, i: int, rel: str) -> bool:
    """Whether ``rel`` (a journaled path) lies outside capture ``i`` of ``kind``'s own place."""
    home = _HOMES.get(kind)
    if home is None:
        return False
    folder, is_dir = home
    parts = rel.split("/")
    depth = folder.count("/") + 1
    if parts[:depth] != folder.split("/") or len(parts) != depth + (2 if is_dir else 1):
        return True
    stem = parts[depth] if is_dir else parts[depth].split(".")[0]
    return not (stem.isdigit() and int(stem) == i)


def _journal_faults(report: "CheckReport", done_by_kind: dict[str, dict[int, dict[str, Any]]]) -> None:
    """Files two completed captures list, and files outside their capture's own folder."""
    owner: dict[str, tuple[str, int]] = {}
    for kind, done in done_by_kind.items():
        for i, e in done.items():
            for f in e.get("files", []):
                rel = f["path"]
                if rel in owner and owner[rel] != (kind, i):
                    other = owner[rel]
                    report.problems.append(Problem(kind, i, rel, "named twice", f"also listed by {other[0]} {other[1]:04d}"))
                owner.setdefault(rel, (kind, i))
                if _misplaced(kind, i, rel):
                    report.problems.append(Problem(kind, i, rel, "misplaced", f"not in the folder of {kind} {i:04d}"))


def _labels(entries: list[AsideEntry], limit: int = 8) -> str:
    text = ", ".join(e.label() for e in entries[:limit])
    return text + (f" and {len(entries) - limit} more" if len(entries) > limit else "")


def check_session(folder: "SessionFolder", decode: bool = True,
                  progress: Callable[[int, int], None] | None = None) -> CheckReport:
    """Verify ``folder`` against its journal; see the module docstring.

    ``progress(checked, total)`` is called after each journaled file is checked (a progress bar)."""

    from mbrig.formats.session import JOURNAL_FILE, KINDS  # (as in _journal_name)

    info = folder.session_info  # raises a clear error for a non-session folder
    report = CheckReport(session=folder.path)
    entries, bad_lines, last_line = folder.journal_lines()
    for n in bad_lines:
        report.problems.append(Problem("journal", None, f"{JOURNAL_FILE} line {n}", "torn", "ignored"))
    seen: dict[tuple[str, int], int] = {}
    discards: dict[tuple[str, int], int] = {}
    for e in entries:
        if e.get("kind") in KINDS:
            key = (e["kind"], int(e["id"]))
            seen[key] = seen.get(key, 0) + 1
        elif e.get("kind") == "discard":
            key = (str(e.get("of")), int(e["id"]))
            seen.pop(key, None)
            discards[key] = discards.get(key, 0) + 1
    for (kind, i), n in seen.items():
        if n > 1:
            report.problems.append(Problem(kind, i, JOURNAL_FILE, "duplicate", f"{n} lines; the last counts"))
    done_by_kind = {kind: folder.completed_entries(kind) for kind in KINDS}
    _journal_faults(report, done_by_kind)
    total = sum(len(e.get("files", [])) for done in done_by_kind.values() for e in done.values())
    for kind, done in done_by_kind.items():
        report.completed[kind] = list(done)
        for i, e in done.items():
            for f in e.get("files", []):
                report.files_checked += 1
                problem = _check_file(folder.path / f["path"], f, decode, cv2, np)
                if problem:
                    report.problems.append(Problem(kind, i, f["path"], problem[0], problem[1]))
                if progress is not None:
                    progress(report.files_checked, total)
    left: set[tuple[str, int]] = set()  # captures an interruption left to take (one line each)
    for kind, parent in (("scene", folder.path / "scenes"), ("stage", folder.path / "calib" / "stage"),
                         ("intrinsics", folder.path / "calib" / "intrinsics")):
        if parent.is_dir():
            done_ids = set(report.completed[kind])
            for p in sorted(parent.iterdir()):
                stem = p.name.split(".")[0]
                if stem.isdigit() and int(stem) not in done_ids and (p.is_dir() == (kind != "intrinsics")):
                    redo = (kind, int(stem)) in discards
                    detail = "discarded for a redo, not yet moved aside" if redo else "incomplete capture"
                    report.problems.append(Problem(kind, int(stem), folder.rel(p), "unjournaled", detail))
                    if (kind, int(stem)) not in left:
                        left.add((kind, int(stem)))
                        report.unfinished.append(f"{kind} {int(stem):04d} was left unfinished")
    if folder.aside_dir.is_dir():
        report.aside = sorted(p.name for p in folder.aside_dir.iterdir())
    report.aside_entries = _aside_entries(report.aside, report.completed, discards)
    latest: dict[tuple[str, int], AsideEntry] = {}
    for e in report.aside_entries:  # oldest first: the last word on an id counts
        if not e.captured_again:
            latest[(e.kind, e.id)] = e
    for e in (e for key, e in latest.items() if key not in left):
        what = "discarded for a redo" if e.intended else "interrupted"
        report.unfinished.append(f"{e.kind} {e.id:04d} was {what} and not captured again")
    report.stale_temps = [folder.rel(p) for p in find_stale_temps(folder.path)]
    if bad_lines and last_line in bad_lines:
        report.unfinished.append("the journal's last line is torn (power lost while a capture was journaled)")
    plan_count = (info.get("plan") or {}).get("count")
    n_scenes = len(report.completed.get("scene", []))
    if isinstance(plan_count, int) and n_scenes < plan_count:
        report.unfinished.append(f"the plan asks for {plan_count} scenes, the journal lists {n_scenes}")
    return report


def _aside_entries(names: list[str], completed: dict[str, list[int]],
                   discards: dict[tuple[str, int], int]) -> list[AsideEntry]:
    """One entry per capture moved aside, oldest first (an intrinsics frame's .png and .json
    are one capture). A name without a recorded reason (older sessions) counts as a redo while
    the journal has discards of that id left to match, else as an interruption."""
    parsed = [(n, p) for n in names if (p := parse_aside_name(n)) is not None]
    pngs = {(p[1], p[3]) for _, p in parsed if p[0] == "intrinsics" and p[2] == ".png"}
    parsed = [(n, p) for n, p in parsed if not (p[0] == "intrinsics" and p[2] == ".json" and (p[1], p[3]) in pngs)]
    parsed.sort(key=lambda np_: np_[0].rsplit(".", 1)[-1])  # by the time it was moved
    left = dict(discards)
    for _, (kind, i, _, reason) in parsed:
        if reason == "redo" and left.get((kind, i), 0) > 0:
            left[(kind, i)] -= 1
    out: list[AsideEntry] = []
    for name, (kind, i, _, reason) in parsed:
        if reason is None and left.get((kind, i), 0) > 0:
            left[(kind, i)] -= 1
            reason = "redo"
        out.append(AsideEntry(name, kind, i, reason, i in completed.get(kind, [])))
    return out


def _check_file(path: Path, f: dict[str, Any], decode: bool, cv2: Any, np: Any) -> tuple[str, str] | None:
    if not path.is_file():
        return "missing", "re-capture"
    if not decode:  # hashes only: stream the file
        data = None
        digest = sha256_file(path)
    else:  # read once: hashed and decoded from memory
        data = path.read_bytes()
        digest = sha256_bytes(data)
    if "sha256" in f and digest != f["sha256"]:
        return "hash", f"SHA-256 {digest[:12]}... != recorded {f['sha256'][:12]}..."
    if data is None:
        return None
    if path.suffix == ".png":
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if data else None
        if img is None:
            return "corrupt", "cannot be decoded"
        if "width" in f and (img.shape[1], img.shape[0]) != (f["width"], f["height"]):
            return "size", f"{img.shape[1]}x{img.shape[0]}, recorded {f['width']}x{f['height']}"
    elif path.suffix == ".npy":
        try:
            arr = np.load(io.BytesIO(data), allow_pickle=False)
        except Exception as exc:  # any decode failure is corruption
            return "corrupt", f"cannot be loaded: {exc}"
        if "shape" in f and list(arr.shape) != list(f["shape"]):
            return "size", f"shape {list(arr.shape)}, recorded {f['shape']}"
    elif path.suffix == ".json":
        try:
            json.loads(data)
        except ValueError:
            return "corrupt", "not JSON"
    return None
