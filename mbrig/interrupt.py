"""A quiet end after Ctrl-C or a kill.

When the interrupt lands while a library is building an object (imageio's PillowPlugin while
scikit-image reads a texture of the virtual rig, say), the half-built object's ``__del__`` can fail
when it is freed, and Python prints that as a traceback ("Exception ignored in ..."), after the
command's own one-line message. Once an interrupt has been seen, such errors are logged at DEBUG
instead; before one, Python's hook reports them as usual. The command line installs this when it
runs as the program (not when tests call ``main`` in their own process), and not with ``--debug``.
"""

from __future__ import annotations

import logging
import signal
import sys
from typing import Any

__all__ = ["note_interrupt", "install_quiet_interrupts"]

log = logging.getLogger(__name__)
_seen = False


def note_interrupt() -> None:
    """Record that the process is being interrupted (a signal handler calls this before raising)."""
    global _seen
    _seen = True


def _unraisable(info: Any) -> None:
    if _seen:
        log.debug("after the interrupt: %s in %r ignored", info.exc_type.__name__, info.object)
        return
    sys.__unraisablehook__(info)


def _sigint(signum: int, frame: Any) -> None:
    note_interrupt()
    raise KeyboardInterrupt


def install_quiet_interrupts() -> None:
    """Route unraisable errors through the hook above, and note Ctrl-C (SIGINT) when Python's own
    handler is the one in place."""
    sys.unraisablehook = _unraisable
    try:
        if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
            signal.signal(signal.SIGINT, _sigint)
    except ValueError:  # not the main thread
        pass
