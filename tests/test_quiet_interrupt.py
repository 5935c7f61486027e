"""After an interrupt, a half-built library object's failing __del__ prints no traceback
(mbrig.interrupt); before one, Python reports it as usual. Run in a child process: the hook is
process-wide."""

from __future__ import annotations

import subprocess
import sys

CHILD = """
import gc
from mbrig.interrupt import install_quiet_interrupts, note_interrupt

class HalfBuilt:
    def __del__(self):
        self.images_to_write  # as imageio's plugin, interrupted in __init__

install_quiet_interrupts()
HalfBuilt(); gc.collect()
print("MARK", file=__import__("sys").stderr, flush=True)
note_interrupt()
HalfBuilt(); gc.collect()
"""


def test_failing_del_is_reported_before_an_interrupt_and_quiet_after_it():
    err = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, timeout=60).stderr
    before, after = err.split("MARK")
    assert "Exception ignored" in before and "AttributeError" in before
    assert "Traceback" not in after and "Exception ignored" not in after
