"""Transports for the simulated Zaber device: a raw-mode pseudo-terminal or a loopback TCP port.

One thread per transport reads bytes, splits them into lines at CR, LF or CRLF, passes each
line to the device and writes the answer with CRLF line ends. It also sends the device's
alerts when a move ends, applies the reply faults (drop, delay, bad checksum, garbage) and
drops the line on a ``disconnect`` fault. ``close()`` stops the thread and closes every fd.

The pty transport keeps its own handle on the slave side, so clients may open and close the
slave path one after the other (each ``mbrig stage`` command is a new process) without the
master seeing a hang-up; output written while no client listens is discarded when the next
client flushes its input (the driver does on open).

The TCP transport serves one client at a time, as a serial-over-TCP bridge does (ser2net with
its default ``max-connections: 1``): a second connection while one is open gets
``Port already in use`` and is closed, with a log line; once the first client has gone, the
next one is served.
"""

from __future__ import annotations

import collections
import errno
import heapq
import logging
import os
import select
import socket
import threading
import time
import tty

from mbrig.capture import zaber_protocol as zp
from mbrig.sim.zaber.device import SimDevice

__all__ = ["LineServer"]

log = logging.getLogger(__name__)

_MAX_LINE = 1024
#: What a second TCP client gets before the connection is closed (ser2net's words).
IN_USE_REPLY = b"Port already in use\r\n"


class LineServer:
    """Serves one :class:`SimDevice` on a pty (``start_pty``) or a TCP port (``start_tcp``)."""

    def __init__(self, device: SimDevice, *, delay_s: float = 1.0, garbage: bytes = b"\x00\xfe\x13 noise \xff") -> None:
        self.device = device
        self.delay_s = float(delay_s)
        self.garbage = garbage
        self.bytes_received = 0
        self.commands: collections.deque[str] = collections.deque(maxlen=10000)
        self.disconnects = 0
        self.refused_clients = 0
        self._lock = threading.Lock()
        self._wake_r, self._wake_w = os.pipe()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._master: int | None = None
        self._slave: int | None = None
        self._listen: socket.socket | None = None
        self._client: socket.socket | None = None
        self._inbuf = b""
        self._due: list[tuple[float, int, bytes]] = []
        self._seq = 0
        self.slave_path = ""
        self.address: tuple[str, int] | None = None

    # ----- start / stop -----------------------------------------------------------------------
    def start_pty(self) -> str:
        """Open a pty pair in raw mode, start serving; return the slave path."""
        self._check_unstarted()
        master, slave = os.openpty()
        tty.setraw(slave)
        tty.setraw(master)
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self.slave_path = os.ttyname(slave)
        self._start_thread()
        log.info("simulated Zaber stage on %s", self.slave_path)
        return self.slave_path

    def start_tcp(self, host: str = "127.0.0.1", port: int = 0) -> tuple[str, int]:
        """Listen on ``host:port`` (0 = any free port), start serving; return the bound address."""
        self._check_unstarted()
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((host, port))
        except OSError:
            sock.close()
            raise
        sock.listen(4)
        self._listen = sock
        self.address = sock.getsockname()[:2]
        self._start_thread()
        log.info("simulated Zaber stage on tcp %s:%d", *self.address)
        return self.address

    def _check_unstarted(self) -> None:
        if self._thread is not None:
            raise RuntimeError("this simulator is already serving")

    def _start_thread(self) -> None:
        self._thread = threading.Thread(target=self._run, name="zaber-sim", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop the thread and close every descriptor (idempotent)."""
        self._stop.set()
        if self._wake_w >= 0:
            try:
                os.write(self._wake_w, b"x")
            except OSError:
                pass
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5)
        self._close_line()
        if self._listen is not None:
            self._listen.close()
            self._listen = None
        for fd in (self._wake_r, self._wake_w):
            if fd >= 0:
                os.close(fd)
        self._wake_r = self._wake_w = -1

    @property
    def serving(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # ----- the loop ---------------------------------------------------------------------------
    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                fds = [self._wake_r]
                if self._master is not None:
                    fds.append(self._master)
                if self._listen is not None:
                    fds.append(self._listen.fileno())
                if self._client is not None:
                    fds.append(self._client.fileno())
                readable, _, _ = select.select(fds, [], [], self._timeout())
                if self._stop.is_set():
                    break
                if self._wake_r in readable:
                    os.read(self._wake_r, 64)
                data = self._read(readable)  # before accepting: a client that has just gone frees the line
                if data:
                    self._feed(data)
                if self._listen is not None and self._listen.fileno() in readable:
                    self._accept()
                alerts, disconnect = self.device.poll()
                for line in alerts:
                    self._write((line + "\r\n").encode("ascii"))
                self._flush_due()
                if disconnect:
                    log.info("simulated disconnect")
                    self.disconnects += 1
                    self._close_line()
        except Exception:  # pragma: no cover - a bug in the simulator: make it visible
            log.exception("zaber simulator thread died")
            raise

    def _timeout(self) -> float:
        t = 0.05
        ev = self.device.next_event_in_s()
        if ev is not None:
            t = min(t, ev + 0.0005)
        if self._due:
            t = min(t, max(self._due[0][0] - time.monotonic(), 0.0))
        return t

    def _accept(self) -> None:
        assert self._listen is not None
        try:
            conn, peer = self._listen.accept()
        except OSError:
            return
        if self._client is not None and not self._client_gone():
            # one serial line, one client at a time (a bridge such as ser2net refuses the second)
            self.refused_clients += 1
            log.warning("simulated stage on tcp %s:%d: refused a second client from %s:%d (the port is in use)",
                        *(self.address or ("?", 0)), *peer[:2])
            try:
                conn.sendall(IN_USE_REPLY)
            except OSError:
                pass
            conn.close()
            return
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn.settimeout(2.0)
        self._client = conn
        self._inbuf = b""

    def _client_gone(self) -> bool:
        """The current TCP client has closed its end (nothing left to read but the end of file)."""
        assert self._client is not None
        readable, _, _ = select.select([self._client.fileno()], [], [], 0)
        if not readable:  # nothing pending, not even the end of file: still connected
            return False
        try:
            data = self._client.recv(1, socket.MSG_PEEK)
        except OSError:
            data = b""
        if data:
            return False
        self._client.close()
        self._client = None
        return True

    def _read(self, readable: list[int]) -> bytes:
        if self._master is not None and self._master in readable:
            try:
                return os.read(self._master, 4096)
            except BlockingIOError:
                return b""
            except OSError as exc:
                if exc.errno == errno.EIO:
                    return b""
                raise
        if self._client is not None and self._client.fileno() in readable:
            try:
                data = self._client.recv(4096)
            except OSError:
                data = b""
            if not data:
                self._client.close()
                self._client = None
            return data
        return b""

    def _feed(self, data: bytes) -> None:
        self.bytes_received += len(data)
        buf = self._inbuf + data
        parts = buf.replace(b"\r\n", b"\n").replace(b"\r", b"\n").split(b"\n")
        self._inbuf = parts.pop()
        if len(self._inbuf) > _MAX_LINE:
            self._inbuf = b""
        for raw in parts:
            if not raw:
                continue
            line = raw.decode("ascii", errors="replace")
            self.commands.append(line)
            self._answer(line)

    def _answer(self, line: str) -> None:
        replies = self.device.handle_line(line)
        if not replies:
            return
        try:
            text = zp.parse_command(line).text
        except zp.ParseError:
            text = ""
        fault = self.device.take_reply_fault(text)
        if fault == "drop_reply":
            log.info("simulated dropped reply to %r", line)
            return
        if fault == "bad_checksum":
            replies = [_corrupt_checksum(replies[0])] + replies[1:]
        payload = "".join(r + "\r\n" for r in replies).encode("ascii")
        if fault == "garbage":
            payload = self.garbage + payload
        if fault == "delay_reply":
            self._seq += 1
            heapq.heappush(self._due, (time.monotonic() + self.delay_s, self._seq, payload))
            return
        self._write(payload)

    def _flush_due(self) -> None:
        now = time.monotonic()
        while self._due and self._due[0][0] <= now:
            _, _, payload = heapq.heappop(self._due)
            self._write(payload)

    def _write(self, payload: bytes) -> None:
        if self._master is not None:
            view = memoryview(payload)
            while view:
                try:
                    n = os.write(self._master, view)
                except BlockingIOError:
                    log.debug("pty full (no client reading): %d bytes dropped", len(view))
                    return
                except OSError:
                    return
                view = view[n:]
        elif self._client is not None:
            try:
                self._client.sendall(payload)
            except OSError:
                self._client.close()
                self._client = None

    def _close_line(self) -> None:
        for fd in (self._master, self._slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None
        if self._client is not None:
            self._client.close()
            self._client = None


def _corrupt_checksum(line: str) -> str:
    """The same line with a checksum that does not match (added if it had none)."""
    if len(line) >= 4 and line[-3] == ":":
        body = line[1:-3]
        return f"{line[0]}{body}:{(zp.checksum(body) + 1) & 0xFF:02X}"
    return f"{line[0]}{line[1:]}:{(zp.checksum(line[1:]) + 1) & 0xFF:02X}"
