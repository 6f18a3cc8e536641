"""Process helpers shared by tests of what a killed process leaves behind."""

from __future__ import annotations

import subprocess
import sys


def ended_pid() -> int:
    """The id of a process of this host that has exited and been waited for, so that no
    running process has it (until the system hands it out again)."""
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid
