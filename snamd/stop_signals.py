"""SIGTERM and SIGINT as a request to stop, for the synchronous commands (``sim``, ``demo``).

Why: by default Ctrl-C raises KeyboardInterrupt wherever the main thread happens to be (a
traceback, exit 130, mission files half written) and SIGTERM kills the process outright;
as PID 1 in a container, which gets no default signal actions, SIGTERM is ignored until
``docker stop`` gives up and sends SIGKILL. A handler that only records the request (and
installed explicitly, so PID 1 has one) lets the mission end the way any other end does.
The daemon is asyncio and uses the loop's handlers instead (``Daemon._install_signals``).
"""

from __future__ import annotations

import signal
import threading
from types import FrameType

STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)


class StopSignals:
    """Once installed, SIGTERM and SIGINT set :attr:`event` and :attr:`signame` (the first).

    :meth:`restore` (or leaving the ``with`` block) puts the previous handlers back. Off the
    main thread (where Python cannot install handlers) it does nothing, so library callers
    on a worker thread keep working.
    """

    def __init__(self) -> None:
        self.event = threading.Event()
        self.signame: str | None = None      # the first stop signal received
        self._previous: dict[int, object] = {}

    def install(self) -> StopSignals:
        """Handle the signals from now on (a command's whole life: its summary, too)."""
        if threading.current_thread() is threading.main_thread():
            for sig in STOP_SIGNALS:
                prev = signal.signal(sig, self._handle)
                self._previous.setdefault(sig, prev)
        return self

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)  # type: ignore[arg-type]
        self._previous.clear()

    def __enter__(self) -> StopSignals:
        return self.install()

    def __exit__(self, *exc: object) -> None:
        self.restore()

    def _handle(self, signum: int, _frame: FrameType | None) -> None:
        # runs on the main thread between two bytecodes: only record (a print here can meet
        # the main thread inside a print: a reentrant-call error); the caller polls
        if self.signame is None:
            self.signame = signal.Signals(signum).name
        self.event.set()
