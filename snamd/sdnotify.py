"""systemd's notification protocol (sd_notify(3)) without libsystemd, and a loop watchdog.

The daemon runs as ``Type=notify``: systemd waits for ``READY=1`` (sent once the MAVLink link
is up) and, with ``WatchdogSec=``, restarts the service when ``WATCHDOG=1`` pings stop. The
pings must prove that the *control loop* advances, not merely that the process is alive, so
:class:`LoopWatchdog` only pings when the loop completed a tick since the previous ping.

The protocol: newline-separated ``KEY=VALUE`` assignments in one ``AF_UNIX``/``SOCK_DGRAM``
datagram to the socket named by ``$NOTIFY_SOCKET`` (a path, or ``@name`` for the abstract
namespace). Without that variable (not started by systemd) every call is a no-op. A send never
raises into the caller: a control loop must not die because the service manager went away;
the first failure is logged as a warning, later ones at debug level.
"""

from __future__ import annotations

import logging
import os
import socket
import time
from collections.abc import Callable, Mapping

log = logging.getLogger(__name__)


class SdNotifier:
    """Sends sd_notify messages to ``$NOTIFY_SOCKET``; silently a no-op when it is unset.

    ``environ`` defaults to ``os.environ`` and is read once, at construction (systemd sets
    the variables before exec; tests pass their own mapping or monkeypatch the environment).
    Meant to be called from one thread (the daemon's asyncio loop); the socket is opened lazily
    and reopened after a failed send.
    """

    def __init__(self, environ: Mapping[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        self._env = dict(env)
        self._addr: str | bytes | None = None
        self._sock: socket.socket | None = None
        self._warned = False
        raw = env.get("NOTIFY_SOCKET", "")
        if not raw:
            return
        if raw.startswith("@"):
            # Abstract namespace: a leading NUL byte instead of '@' (sd_notify(3)).
            self._addr = b"\0" + raw[1:].encode()
        elif raw.startswith("/"):
            self._addr = raw
        else:
            log.warning("NOTIFY_SOCKET=%r is neither a path nor an @abstract name; "
                        "systemd notifications disabled", raw[:80])

    @property
    def enabled(self) -> bool:
        """True when a notification socket is configured (started by systemd)."""
        return self._addr is not None

    # ------------------------------------------------------------------ messages

    def notify(self, *assignments: str) -> bool:
        """Send ``KEY=VALUE`` assignments in one datagram; True if it was sent."""
        if self._addr is None or not assignments:
            return False
        payload = "\n".join(assignments).encode()
        try:
            if self._sock is None:
                s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                s.setblocking(False)
                self._sock = s
            self._sock.sendto(payload, self._addr)
        except OSError as e:
            self._report_failure(e)
            self._close()  # a fresh socket next time (e.g. after the manager re-executed)
            return False
        return True

    def ready(self, status: str | None = None) -> bool:
        """Start-up finished (``Type=notify`` leaves 'activating'); optional status line."""
        extra = (f"STATUS={_one_line(status)}",) if status is not None else ()
        return self.notify("READY=1", *extra)

    def status(self, text: str) -> bool:
        """Free-form status shown by ``systemctl status`` (one line)."""
        return self.notify(f"STATUS={_one_line(text)}")

    def watchdog(self) -> bool:
        """Keep-alive ping for ``WatchdogSec=``; see :class:`LoopWatchdog` for when to call."""
        return self.notify("WATCHDOG=1")

    def stopping(self, status: str | None = None) -> bool:
        """Shutdown begun (the daemon holds, flushes the map, then exits)."""
        extra = (f"STATUS={_one_line(status)}",) if status is not None else ()
        return self.notify("STOPPING=1", *extra)

    def reloading(self) -> bool:
        """Configuration reload begun; ``MONOTONIC_USEC`` as ``Type=notify-reload`` wants."""
        now_us = time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000
        return self.notify("RELOADING=1", f"MONOTONIC_USEC={now_us}")

    def extend_timeout_us(self, usec: int) -> bool:
        """Ask for ``usec`` more before the start/stop timeout fires (e.g. waiting for PX4)."""
        if isinstance(usec, bool) or not isinstance(usec, int) or usec <= 0:
            log.warning("extend_timeout_us: %r is not a positive whole number of "
                        "microseconds; not sent", usec)
            return False
        return self.notify(f"EXTEND_TIMEOUT_USEC={usec}")

    # ------------------------------------------------------------------ watchdog

    def watchdog_interval_s(self) -> float | None:
        """Seconds between watchdog pings, or None when the watchdog is off for this process.

        Like sd_watchdog_enabled(3): ``$WATCHDOG_USEC`` is the timeout, and ``$WATCHDOG_PID``,
        when set, must be this process (a child must not ping for its parent). The period is
        half the timeout, the margin sd_watchdog_enabled(3) recommends. A malformed value is
        logged and treated as 'no watchdog'.
        """
        raw_usec = self._env.get("WATCHDOG_USEC")
        if raw_usec is None:
            return None
        raw_pid = self._env.get("WATCHDOG_PID")
        if raw_pid is not None:
            pid = _parse_positive_int(raw_pid)
            if pid is None:
                log.warning("WATCHDOG_PID=%r is not a process id; watchdog disabled",
                            raw_pid[:40])
                return None
            if pid != os.getpid():
                log.info("WATCHDOG_PID=%d is not this process (%d); watchdog not ours",
                         pid, os.getpid())
                return None
        usec = _parse_positive_int(raw_usec)
        if usec is None:
            log.warning("WATCHDOG_USEC=%r is not a positive whole number of microseconds; "
                        "watchdog disabled", raw_usec[:40])
            return None
        return usec / 2e6

    # ------------------------------------------------------------------ internals

    def _report_failure(self, e: OSError) -> None:
        if not self._warned:
            self._warned = True
            log.warning("systemd notification to %r failed (%s); further failures are "
                        "logged at debug level", self._shown_addr(), e.strerror or e)
        else:
            log.debug("systemd notification failed again: %s", e)

    def _shown_addr(self) -> str:
        a = self._addr
        return "@" + a[1:].decode(errors="replace") if isinstance(a, bytes) else str(a)

    def _close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def close(self) -> None:
        """Release the socket (later calls open a new one)."""
        self._close()


class LoopWatchdog:
    """Pings ``WATCHDOG=1`` only while the control loop makes progress.

    The control loop calls :meth:`tick_advanced` at the end of every tick it completes; someone
    (the loop itself or a timer task) calls :meth:`maybe_ping` often, at least once per
    interval. A ping goes out when the interval has elapsed since the previous ping *and* a
    tick completed since then, so a stalled loop stops the pings and systemd restarts the
    service after ``WatchdogSec``. ``interval_s`` overrides the notifier's
    ``watchdog_interval_s()``; with neither, the watchdog is disabled and nothing is sent.
    """

    def __init__(self, notifier: SdNotifier, clock: Callable[[], float] = time.monotonic,
                 interval_s: float | None = None) -> None:
        self._notifier = notifier
        self._clock = clock
        self.interval_s = interval_s if interval_s is not None else notifier.watchdog_interval_s()
        self._advanced = False
        self._last_ping_s: float | None = None
        self.last_tick_s: float | None = None
        self.pings = 0  # WATCHDOG=1 datagrams actually sent

    @property
    def enabled(self) -> bool:
        return self.interval_s is not None and self.interval_s > 0.0

    def tick_advanced(self, now: float | None = None) -> None:
        """The control loop completed a tick at ``now`` (default: the clock)."""
        self.last_tick_s = self._clock() if now is None else now
        self._advanced = True

    def maybe_ping(self, now: float | None = None) -> bool:
        """Send ``WATCHDOG=1`` if due and the loop advanced since the last ping; True if sent."""
        if not self.enabled or not self._advanced:
            return False
        t = self._clock() if now is None else now
        if self._last_ping_s is not None and t - self._last_ping_s < self.interval_s:
            return False
        sent = self._notifier.watchdog()
        # Progress is consumed even if the send failed: a failed send must not let the next
        # call ping on behalf of ticks that happened before it.
        self._advanced = False
        self._last_ping_s = t
        self.pings += sent
        return sent


def _one_line(text: str) -> str:
    """A STATUS value may not contain newlines (they separate assignments)."""
    return " ".join(str(text).splitlines())


def _parse_positive_int(raw: str) -> int | None:
    s = raw.strip()
    if not s.isdigit() or not s.isascii():
        return None
    v = int(s)
    return v if v > 0 else None
