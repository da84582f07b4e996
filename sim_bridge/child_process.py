"""Children that die with their parent: the demo's two processes and PX4 SITL.

A simulated autopilot, daemon or PX4 left running after its launcher died would keep
flying (and holding ports, PX4's lock files) with nobody to stop it. On Linux the child asks
the kernel for SIGTERM when its parent thread exits (prctl PR_SET_PDEATHSIG); elsewhere this
is a no-op.
"""

from __future__ import annotations

import ctypes
import signal
import sys

PR_SET_PDEATHSIG = 1      # linux/prctl.h
try:      # resolved here, not in the forked child (dlopen after a fork can deadlock)
    _prctl = ctypes.CDLL(None, use_errno=True).prctl if sys.platform == "linux" else None
except (OSError, AttributeError):  # pragma: no cover - a libc without prctl
    _prctl = None


def term_with_parent() -> None:
    """``preexec_fn`` for subprocess.Popen: SIGTERM when the parent dies. Runs between fork
    and exec, so it only calls prctl."""
    if _prctl is not None:
        _prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM))
