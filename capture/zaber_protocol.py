"""The Zaber ASCII protocol as pure functions: formatting, parsing, checksums, flags, units.

Messages (one line each, ``\\n`` or ``\\r\\n`` terminated)::

    /1 1 07 move abs 20160:CC          command: device, axis, message ID (0-99, 1-2 digits), text
    @01 1 07 OK BUSY -- 0:CC           reply: address, axis, ID, OK|RJ, BUSY|IDLE, flag, data
    #01 1 07 cont more data:CC         info line (help text, or the continuation of a reply)
    !01 1 IDLE --:CC                   alert (``comm.alert 1``: sent when a move ends)

``CC`` is the checksum: ``(256 - sum of the bytes between the start character and the colon)
& 0xFF`` as two uppercase hex digits. A reply whose data ends in ``\\`` continues on the
following ``#.. cont`` info lines (replies longer than ``comm.packet.size.max`` are split).

The warning field shows the highest-priority flag (faults ``F*`` over warnings ``W*`` over
notices ``N*``), ``--`` when there is none; the ``warnings`` command lists them all as
``NN F1 F2 ...``.

Units (Zaber's integer data): position in microsteps; ``maxspeed`` data =
microsteps/s x 1.6384; ``accel`` data = microsteps/s^2 x 1.6384 / 10000.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from mbrig.capture.zaber_flags import FAULT_FLAGS, FLAG_INFO, flag_priority, highest_flag, is_fault

__all__ = [
    "ParseError",
    "Reply",
    "Info",
    "Alert",
    "Message",
    "checksum",
    "with_checksum",
    "format_command",
    "format_reply",
    "format_info",
    "format_alert",
    "parse_message",
    "parse_command",
    "ParsedCommand",
    "split_data",
    "FLAG_INFO",
    "FAULT_FLAGS",
    "is_fault",
    "flag_priority",
    "highest_flag",
    "REJECT_ADVICE",
    "RESENDABLE",
    "reject_advice",
    "SPEED_UNIT",
    "ACCEL_UNIT",
    "speed_to_data",
    "data_to_speed",
    "accel_to_data",
    "data_to_accel",
    "move_time_s",
]

SPEED_UNIT = 1.6384  # maxspeed data per (microstep/s)
ACCEL_UNIT = 1.6384 / 10000.0  # accel data per (microstep/s^2)

#: reason -> what it means and what to do (the reasons: Zaber's firmware 7 protocol manual, as
#: issue 30 lists them, and an open-source client's rejection table; the advice is mbrig's and the
#: meanings marked "unverified" in docs/stage.md are read from the reason's name).
REJECT_ADVICE: dict[str, str] = {
    "AGAIN": "the device could not take the command just now and did not execute it; it may be resent "
             "(mbrig resends it a few times)",
    "BADDATA": "a value is out of range or malformed (check the target against the stage limits)",
    "BADCOMMAND": "the device does not know this command or setting (check the firmware version)",
    "BADAXIS": "the axis number does not exist on this device (check --axis)",
    "DEVICEONLY": "this command or setting is device-scope: send it to axis 0",
    "AXISONLY": "this command or setting is axis-scope: send it to an axis (check --axis)",
    "BADMESSAGEID": "the message ID is not 00-99",
    "BADSPLIT": "a command split over several packets was malformed: send it in one line",
    "DRIVERDISABLED": "the motor driver is off (flag FO or FD), so nothing can move: check the power supply, "
                      "enable the driver (`driver enable`) or power-cycle the stage, then home it",
    "INACTIVE": "the axis has no active peripheral (no stage connected, or a new one not yet activated): check "
                "the stage cable, then activate it (`activate`, or Zaber Launcher)",
    "NOTSUPPORTED": "this device or firmware does not support the command or setting here: check the product's "
                    "protocol manual and the firmware version",
    "REMOTE": "the axis is under remote control by another device or controller, which refuses this command: "
              "release it there, then retry",
    "FULL": "the device's command buffer is full; retry",
    "PARKED": "the axis is parked: unpark it first (`tools parking unpark`)",
    "STATUSBUSY": "the axis is busy: wait for IDLE first",
    "NOACCESS": "the setting needs a higher access level (`system.access`)",
    "LOCKSTEP": "the axis is in a lockstep group: command the group, or disable lockstep",
    "BRAKECLOSED": "the brake is closed: open it first",
    "SYSTEMERROR": "the device reports a system error (flag FF): power-cycle it and contact Zaber if it repeats",
}
#: Rejections after which the same command may simply be sent again.
RESENDABLE = frozenset({"AGAIN"})


def reject_advice(reason: str) -> str:
    """What ``RJ ... reason`` means and what to do (any reason, known to the table or not)."""
    return REJECT_ADVICE.get(reason, "see the Zaber ASCII protocol manual for this reason")


class ParseError(ValueError):
    """A line that is not a well-formed Zaber ASCII message (or fails its checksum)."""


def checksum(body: str) -> int:
    """Zaber's longitudinal checksum of ``body`` (the text between start character and colon)."""
    return (256 - (sum(body.encode("ascii")) & 0xFF)) & 0xFF


def with_checksum(body: str) -> str:
    """``body`` + ``:CC``."""
    return f"{body}:{checksum(body):02X}"


def format_command(device: int, axis: int, msg_id: int | None, text: str, add_checksum: bool = True) -> bytes:
    """The bytes of one command line, e.g. ``b"/1 1 07 get pos:CC\\n"``."""
    if not 0 <= device <= 99 or not 0 <= axis <= 9:
        raise ValueError(f"device {device} / axis {axis} out of range")
    if msg_id is not None and not 0 <= msg_id <= 99:
        raise ValueError(f"message id {msg_id} is not 00-99")
    parts = [str(device), str(axis)]
    if msg_id is not None:
        parts.append(f"{msg_id:02d}")
    if text:
        parts.append(text)
    body = " ".join(parts)
    line = with_checksum(body) if add_checksum else body
    return b"/" + line.encode("ascii") + b"\n"


@dataclass(frozen=True)
class Reply:
    """``@DD A [ID] OK|RJ BUSY|IDLE FLAG data``; ``data`` already joined with continuations."""

    device: int
    axis: int
    msg_id: int | None
    ok: bool
    busy: bool
    flag: str  # "--" when none
    data: str

    @property
    def continues(self) -> bool:
        """The data ends with ``\\``: more follows on ``#.. cont`` lines."""
        return self.data.endswith("\\")


@dataclass(frozen=True)
class Info:
    """``#DD A [ID] text`` (help text, or ``cont ...`` continuing a reply)."""

    device: int
    axis: int
    msg_id: int | None
    text: str

    @property
    def is_continuation(self) -> bool:
        return self.text == "cont" or self.text.startswith("cont ")


@dataclass(frozen=True)
class Alert:
    """``!DD A BUSY|IDLE FLAG [data]``: unsolicited, never a reply."""

    device: int
    axis: int
    busy: bool
    flag: str
    data: str


Message = Reply | Info | Alert


def _split_checksum(body: str) -> str:
    """Strip and verify a trailing ``:CC``; raise ParseError when it does not match."""
    if len(body) >= 3 and body[-3] == ":":
        cc = body[-2:]
        text = body[:-3]
        try:
            got = int(cc, 16)
        except ValueError as exc:
            raise ParseError(f"bad checksum field {cc!r}") from exc
        if got != checksum(text):
            raise ParseError(f"checksum mismatch in {body!r}")
        return text
    return body


def parse_message(line: str) -> Message:
    """Parse one reply/info/alert line (without its line end). Raises ``ParseError``."""
    line = line.strip()
    if len(line) < 2 or line[0] not in "@#!":
        raise ParseError(f"not a Zaber message: {line!r}")
    kind, body = line[0], line[1:]
    try:
        body.encode("ascii")
    except UnicodeEncodeError as exc:
        raise ParseError(f"non-ASCII message: {line!r}") from exc
    body = _split_checksum(body)
    tokens = body.split(" ")
    try:
        if len(tokens[0]) != 2:
            raise ParseError(f"address field {tokens[0]!r} is not two digits")
        device, axis = int(tokens[0]), int(tokens[1])
        rest = tokens[2:]
        msg_id = None
        if kind in "@#" and rest and rest[0].isdigit() and len(rest[0]) <= 2:  # ids 0-99, 1 or 2 digits
            msg_id = int(rest[0])
            rest = rest[1:]
        if kind == "@":
            if len(rest) < 3 or rest[0] not in ("OK", "RJ") or rest[1] not in ("BUSY", "IDLE"):
                raise ParseError(f"malformed reply: {line!r}")
            return Reply(device, axis, msg_id, rest[0] == "OK", rest[1] == "BUSY", rest[2], " ".join(rest[3:]))
        if kind == "#":
            return Info(device, axis, msg_id, " ".join(rest))
        if len(rest) < 2 or rest[0] not in ("BUSY", "IDLE"):
            raise ParseError(f"malformed alert: {line!r}")
        return Alert(device, axis, rest[0] == "BUSY", rest[1], " ".join(rest[2:]))
    except (IndexError, ValueError) as exc:
        if isinstance(exc, ParseError):
            raise
        raise ParseError(f"malformed message: {line!r}") from exc


def _fmt(kind: str, fields: list[str], add_checksum: bool) -> str:
    body = " ".join(f for f in fields if f != "")
    return kind + (with_checksum(body) if add_checksum else body)


def format_reply(device: int, axis: int, msg_id: int | None, ok: bool, busy: bool, flag: str, data: str,
                 add_checksum: bool = False) -> str:
    """One reply line (no line end)."""
    mid = "" if msg_id is None else f"{msg_id:02d}"
    return _fmt("@", [f"{device:02d}", str(axis), mid, "OK" if ok else "RJ", "BUSY" if busy else "IDLE",
                      flag or "--", data], add_checksum)


def format_info(device: int, axis: int, msg_id: int | None, text: str, add_checksum: bool = False) -> str:
    mid = "" if msg_id is None else f"{msg_id:02d}"
    return _fmt("#", [f"{device:02d}", str(axis), mid, text], add_checksum)


def format_alert(device: int, axis: int, busy: bool, flag: str, data: str = "", add_checksum: bool = False) -> str:
    return _fmt("!", [f"{device:02d}", str(axis), "BUSY" if busy else "IDLE", flag or "--", data], add_checksum)


@dataclass(frozen=True)
class ParsedCommand:
    """A command as a device sees it. ``device``/``axis`` default to 0 when omitted."""

    device: int
    axis: int
    msg_id: int | None
    words: tuple[str, ...]

    @property
    def text(self) -> str:
        return " ".join(self.words)


def parse_command(line: str) -> ParsedCommand:
    """Parse ``/[dev [axis [id]]] words[:CC]``; raises ``ParseError`` (bad checksum included)."""
    line = line.strip()
    if not line.startswith("/"):
        raise ParseError(f"not a command: {line!r}")
    try:
        body = line[1:].encode("ascii").decode("ascii")
    except UnicodeError as exc:
        raise ParseError("non-ASCII command") from exc
    body = _split_checksum(body)
    tokens = [t for t in body.split(" ") if t]
    numbers: list[int] = []
    while tokens and tokens[0].isdigit() and len(numbers) < 3:
        numbers.append(int(tokens.pop(0)))
    device = numbers[0] if numbers else 0
    axis = numbers[1] if len(numbers) > 1 else 0
    msg_id = numbers[2] if len(numbers) > 2 else None
    return ParsedCommand(device, axis, msg_id, tuple(tokens))


def split_data(data: str, limit: int) -> list[str]:
    """Split reply data into packets of at most ``limit`` characters of data (word boundaries);
    every packet but the last ends with `` \\``."""
    words = data.split(" ")
    packets: list[str] = []
    current = ""
    for word in words:
        candidate = word if not current else f"{current} {word}"
        if current and len(candidate) + 2 > limit:
            packets.append(current + " \\")
            current = word
        else:
            current = candidate
    packets.append(current)
    return packets


def speed_to_data(microsteps_per_s: float) -> int:
    return int(round(microsteps_per_s * SPEED_UNIT))


def data_to_speed(data: int | float) -> float:
    """maxspeed data -> microsteps/s."""
    return float(data) / SPEED_UNIT


def accel_to_data(microsteps_per_s2: float) -> int:
    return int(round(microsteps_per_s2 * ACCEL_UNIT))


def data_to_accel(data: int | float) -> float:
    """accel data -> microsteps/s^2."""
    return float(data) / ACCEL_UNIT


def move_time_s(distance: float, vmax: float, amax: float) -> float:
    """Duration of a rest-to-rest trapezoidal move over ``distance`` (any consistent units:
    e.g. microsteps, microsteps/s, microsteps/s^2)."""
    distance = abs(distance)
    if distance <= vmax * vmax / amax:
        return 2 * math.sqrt(distance / amax)
    return distance / vmax + vmax / amax
