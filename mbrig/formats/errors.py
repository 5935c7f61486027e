"""The formats layer's error family: a file of the session or run folder that is missing,
malformed or inconsistent. Each message names the file (and the field) and what to do."""

from __future__ import annotations

from mbrig.errors import MbrigError

__all__ = ["FormatError", "BoardSpecError", "RigFileError", "SessionFormatError"]


class FormatError(MbrigError):
    """An on-disk file cannot be read or written as its format requires."""


class BoardSpecError(FormatError):
    """A board spec file (board.toml / .json) is missing, malformed or inconsistent."""


class RigFileError(FormatError):
    """rig.json (or camera.yaml) is missing, malformed or of an unknown version."""


class SessionFormatError(FormatError):
    """A session folder's session.json, journal.jsonl or meta.json is missing or malformed,
    or the folder is locked by another capture."""
