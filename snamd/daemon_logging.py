"""The daemon's log records: off the control loop, to the terminal/journal and log.txt.

Every snamd record goes through a queue: the handlers' file and terminal writes happen on
the listener's thread, not on the control loop. Each mission's ``log.txt`` is a handler
added for the mission and removed after it.
"""

from __future__ import annotations

import contextlib
import logging
import logging.handlers
import queue
import sys
from pathlib import Path

log = logging.getLogger("snamd.daemon")
_FORMAT = "%(asctime)s %(levelname)-7s %(name)s: %(message)s"


class _Fanout(logging.Handler):
    """The queue listener's one handler: hands each record to a mutable list of handlers
    (so the mission's log file can be added and removed while the listener runs)."""

    def __init__(self, handlers: list[logging.Handler]):
        super().__init__()
        self.handlers = list(handlers)

    def emit(self, record: logging.LogRecord) -> None:
        for h in list(self.handlers):
            if record.levelno >= h.level:
                h.handle(record)


class _MissionLogHandler(logging.FileHandler):
    """The mission's log.txt. A write error (disk full) is reported once on the other
    handlers and the file handler drops itself, instead of logging's default of a
    traceback on stderr for every record."""

    def __init__(self, path: Path, fanout: _Fanout):
        super().__init__(path)
        self._fanout = fanout

    def handleError(self, record: logging.LogRecord) -> None:  # noqa: N802 (logging's name)
        with contextlib.suppress(ValueError):
            self._fanout.handlers.remove(self)
        err = sys.exc_info()[1]
        for h in list(self._fanout.handlers):
            h.handle(logging.LogRecord("snamd.daemon", logging.ERROR, __file__, 0,
                                       "log.txt: %s; no more lines go to it (the journal "
                                       "keeps them)", (err,), None))


class LogRouting:
    """:meth:`start` routes the "snamd" logger through the queue, :meth:`stop` puts its
    handlers back; :meth:`mission_log` opens (a folder) or closes (None) log.txt."""

    def __init__(self) -> None:
        self._listener: logging.handlers.QueueListener | None = None
        self._fanout = _Fanout([])
        self._file_handler: logging.Handler | None = None

    def start(self) -> None:
        root = logging.getLogger("snamd")
        handlers = [h for h in root.handlers if not isinstance(h, logging.handlers.QueueHandler)]
        if not handlers:
            h = logging.StreamHandler()
            h.setFormatter(logging.Formatter(_FORMAT))
            handlers = [h]
        for h in handlers:
            root.removeHandler(h)
        q: queue.SimpleQueue = queue.SimpleQueue()
        self._fanout = _Fanout(handlers)
        root.addHandler(logging.handlers.QueueHandler(q))
        if root.level == logging.NOTSET:
            root.setLevel(logging.INFO)
        root.propagate = False
        self._listener = logging.handlers.QueueListener(q, self._fanout,
                                                        respect_handler_level=False)
        self._listener.start()

    def stop(self) -> None:
        if self._listener is not None:
            self._listener.stop()
            root = logging.getLogger("snamd")
            for h in list(root.handlers):
                if isinstance(h, logging.handlers.QueueHandler):
                    root.removeHandler(h)
            for h in self._fanout.handlers:
                if h is not self._file_handler:
                    root.addHandler(h)
            root.propagate = True

    def mission_log(self, folder: Path | None) -> None:
        fh, self._file_handler = self._file_handler, None
        if fh is not None:
            with contextlib.suppress(ValueError):
                self._fanout.handlers.remove(fh)
            try:
                fh.close()
            except OSError as e:          # a full disk: the terminal/journal still has it
                log.error("log.txt: %s", e)
        if folder is not None:
            try:
                fh = _MissionLogHandler(folder / "log.txt", self._fanout)
            except OSError as e:
                log.error("log.txt: cannot open (%s); logging to the terminal/journal only", e)
                return
            fh.setFormatter(logging.Formatter(_FORMAT))
            self._file_handler = fh
            self._fanout.handlers.append(fh)
