"""sd_notify over real AF_UNIX datagram sockets, WATCHDOG_USEC parsing, the loop watchdog."""

from __future__ import annotations

import logging
import os
import socket
import tempfile
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from snamd.sdnotify import LoopWatchdog, SdNotifier

# An AF_UNIX path must fit in sun_path (108 bytes with the terminating NUL).
_SUN_PATH_MAX = 107


class Receiver:
    """The service manager's end: a bound datagram socket."""

    def __init__(self, sock: socket.socket, notify_socket: str) -> None:
        self.sock = sock
        self.notify_socket = notify_socket

    def recv(self) -> bytes:
        self.sock.settimeout(10.0)
        return self.sock.recv(4096)

    def pending(self) -> list[bytes]:
        """Every datagram already queued (AF_UNIX delivers at sendto time)."""
        self.sock.setblocking(False)
        out = []
        while True:
            try:
                out.append(self.sock.recv(4096))
            except BlockingIOError:
                return out


@pytest.fixture
def path_receiver(tmp_path: Path) -> Iterator[Receiver]:
    path = tmp_path / "notify"
    short_dir = None
    if len(os.fsencode(path)) > _SUN_PATH_MAX:
        short_dir = tempfile.mkdtemp(prefix="sdn")
        path = Path(short_dir) / "notify"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(str(path))
    yield Receiver(s, str(path))
    s.close()
    path.unlink(missing_ok=True)
    if short_dir:
        os.rmdir(short_dir)


@pytest.fixture
def abstract_receiver() -> Iterator[Receiver]:
    name = f"snamd-test-{os.getpid()}-{uuid.uuid4().hex}"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(b"\0" + name.encode())
    yield Receiver(s, "@" + name)
    s.close()


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    for k in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"):
        monkeypatch.delenv(k, raising=False)


# ---------------------------------------------------------------------- messages


def test_no_notify_socket_is_a_silent_noop(caplog: pytest.LogCaptureFixture) -> None:
    n = SdNotifier()
    assert not n.enabled
    with caplog.at_level(logging.DEBUG, logger="snamd.sdnotify"):
        assert n.ready("up") is False
        assert n.watchdog() is False
        assert n.status("x") is False
        assert n.stopping() is False
    assert caplog.records == []
    assert n.watchdog_interval_s() is None


def test_exact_payloads_on_a_path_socket(path_receiver: Receiver,
                                         monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("NOTIFY_SOCKET", path_receiver.notify_socket)
    n = SdNotifier()
    assert n.enabled
    assert n.ready() is True
    assert path_receiver.recv() == b"READY=1"
    assert n.ready("MAVLink link up") is True
    assert path_receiver.recv() == b"READY=1\nSTATUS=MAVLink link up"
    assert n.status("exploring, 120 map points") is True
    assert path_receiver.recv() == b"STATUS=exploring, 120 map points"
    assert n.watchdog() is True
    assert path_receiver.recv() == b"WATCHDOG=1"
    assert n.stopping() is True
    assert path_receiver.recv() == b"STOPPING=1"
    assert n.stopping("holding, flushing map") is True
    assert path_receiver.recv() == b"STOPPING=1\nSTATUS=holding, flushing map"
    assert n.extend_timeout_us(30_000_000) is True
    assert path_receiver.recv() == b"EXTEND_TIMEOUT_USEC=30000000"
    n.close()


def test_status_newlines_cannot_inject_assignments(path_receiver: Receiver,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("NOTIFY_SOCKET", path_receiver.notify_socket)
    n = SdNotifier()
    n.status("bad\nREADY=1")
    assert path_receiver.recv() == b"STATUS=bad READY=1"


def test_reloading_carries_monotonic_usec(path_receiver: Receiver,
                                          monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("NOTIFY_SOCKET", path_receiver.notify_socket)
    before_us = time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000
    assert SdNotifier().reloading() is True
    lines = path_receiver.recv().decode().split("\n")
    assert lines[0] == "RELOADING=1"
    key, value = lines[1].split("=")
    assert key == "MONOTONIC_USEC" and int(value) >= before_us


def test_extend_timeout_rejects_bad_values(path_receiver: Receiver,
                                           monkeypatch: pytest.MonkeyPatch,
                                           caplog: pytest.LogCaptureFixture) -> None:
    monkeypatch.setenv("NOTIFY_SOCKET", path_receiver.notify_socket)
    n = SdNotifier()
    with caplog.at_level(logging.WARNING, logger="snamd.sdnotify"):
        assert n.extend_timeout_us(0) is False
        assert n.extend_timeout_us(1.5) is False  # type: ignore[arg-type]
    assert path_receiver.pending() == []
    assert len(caplog.records) == 2


def test_abstract_socket(abstract_receiver: Receiver, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("NOTIFY_SOCKET", abstract_receiver.notify_socket)
    n = SdNotifier()
    assert n.ready() is True
    assert abstract_receiver.recv() == b"READY=1"
    assert n.watchdog() is True
    assert abstract_receiver.recv() == b"WATCHDOG=1"


def test_explicit_environ_mapping_wins(path_receiver: Receiver) -> None:
    n = SdNotifier({"NOTIFY_SOCKET": path_receiver.notify_socket})
    assert n.ready() is True
    assert path_receiver.recv() == b"READY=1"


def test_failing_send_never_raises_and_is_logged_once(tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch,
                                                      caplog: pytest.LogCaptureFixture) -> None:
    monkeypatch.setenv("NOTIFY_SOCKET", str(tmp_path / "nobody-listens"))
    n = SdNotifier()
    with caplog.at_level(logging.DEBUG, logger="snamd.sdnotify"):
        results = [n.watchdog() for _ in range(5)]
    assert results == [False] * 5
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1
    assert "nobody-listens" in warnings[0].getMessage()
    assert len([r for r in caplog.records if r.levelno == logging.DEBUG]) == 4


def test_recovers_when_the_socket_appears_later(tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "n"
    if len(os.fsencode(path)) > _SUN_PATH_MAX:
        pytest.skip("tmp_path too long for an AF_UNIX path")
    monkeypatch.setenv("NOTIFY_SOCKET", str(path))
    n = SdNotifier()
    assert n.watchdog() is False
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(str(path))
    try:
        assert n.watchdog() is True
        s.settimeout(10.0)
        assert s.recv(64) == b"WATCHDOG=1"
    finally:
        s.close()


def test_full_receiver_does_not_block_the_sender(path_receiver: Receiver,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    """Nobody reads the socket: sends must fail fast (EAGAIN), never block the loop."""
    monkeypatch.setenv("NOTIFY_SOCKET", path_receiver.notify_socket)
    n = SdNotifier()
    outcome: list[bool] = []

    def flood() -> None:
        for _ in range(100_000):
            if not n.watchdog():
                outcome.append(False)
                return
        outcome.append(True)

    t = threading.Thread(target=flood, daemon=True)
    t.start()
    t.join(timeout=60.0)
    assert not t.is_alive(), "sd_notify blocked on a full receiver"
    assert outcome == [False]  # the queue filled and the send failed instead of blocking
    assert path_receiver.pending()[0] == b"WATCHDOG=1"


def test_malformed_notify_socket_disables(monkeypatch: pytest.MonkeyPatch,
                                          caplog: pytest.LogCaptureFixture) -> None:
    monkeypatch.setenv("NOTIFY_SOCKET", "relative/path")
    with caplog.at_level(logging.WARNING, logger="snamd.sdnotify"):
        n = SdNotifier()
    assert not n.enabled
    assert n.ready() is False
    assert len(caplog.records) == 1 and "NOTIFY_SOCKET" in caplog.records[0].getMessage()


# ---------------------------------------------------------------------- WATCHDOG_USEC


def test_watchdog_interval_is_half_the_timeout(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")
    assert SdNotifier().watchdog_interval_s() == pytest.approx(1.0)
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    assert SdNotifier().watchdog_interval_s() == pytest.approx(1.0)
    monkeypatch.setenv("WATCHDOG_USEC", "500")
    assert SdNotifier().watchdog_interval_s() == pytest.approx(250e-6)


def test_watchdog_for_another_pid_is_not_ours(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid() + 1))
    assert SdNotifier().watchdog_interval_s() is None


@pytest.mark.parametrize("usec", ["", "abc", "0", "-5", "1.5", "2e6", "٣"])
def test_garbage_watchdog_usec_is_logged_and_disabled(usec: str,
                                                      monkeypatch: pytest.MonkeyPatch,
                                                      caplog: pytest.LogCaptureFixture) -> None:
    monkeypatch.setenv("WATCHDOG_USEC", usec)
    with caplog.at_level(logging.WARNING, logger="snamd.sdnotify"):
        assert SdNotifier().watchdog_interval_s() is None
    assert len(caplog.records) == 1 and "WATCHDOG_USEC" in caplog.records[0].getMessage()


def test_garbage_watchdog_pid_is_logged_and_disabled(monkeypatch: pytest.MonkeyPatch,
                                                     caplog: pytest.LogCaptureFixture) -> None:
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")
    monkeypatch.setenv("WATCHDOG_PID", "me")
    with caplog.at_level(logging.WARNING, logger="snamd.sdnotify"):
        assert SdNotifier().watchdog_interval_s() is None
    assert len(caplog.records) == 1 and "WATCHDOG_PID" in caplog.records[0].getMessage()


# ---------------------------------------------------------------------- LoopWatchdog


def _run_loop(wd: LoopWatchdog, t0: float, t1: float, dt: float, advancing: bool) -> int:
    """Simulated 50 Hz loop from t0 to t1 (times are arguments, no sleeping)."""
    pings = 0
    n = round((t1 - t0) / dt)
    for i in range(n):
        t = t0 + i * dt
        if advancing:
            wd.tick_advanced(t)
        pings += wd.maybe_ping(t)
    return pings


def test_loop_watchdog_pings_at_the_interval_while_the_loop_advances(
        path_receiver: Receiver, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("NOTIFY_SOCKET", path_receiver.notify_socket)
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")  # WatchdogSec=2s
    wd = LoopWatchdog(SdNotifier())
    assert wd.interval_s == pytest.approx(1.0)
    pings = _run_loop(wd, 0.0, 5.0, 0.02, advancing=True)
    # t = 0, 1, 2, 3, 4 (each at the first tick at or after the interval)
    assert pings == 5 and wd.pings == 5
    assert path_receiver.pending() == [b"WATCHDOG=1"] * 5


def test_loop_watchdog_stops_pinging_when_the_loop_stalls(
        path_receiver: Receiver, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("NOTIFY_SOCKET", path_receiver.notify_socket)
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")
    wd = LoopWatchdog(SdNotifier())
    assert _run_loop(wd, 0.0, 3.0, 0.02, advancing=True) == 3  # t = 0, 1, 2
    path_receiver.pending()
    # The loop stalls at t = 3, but whatever calls maybe_ping keeps calling it. One last ping
    # (at t = 3) vouches for the ticks of 2.02..2.98; after it none, so systemd's 2 s watchdog
    # fires at t = 5 and restarts the service.
    assert _run_loop(wd, 3.0, 13.0, 0.02, advancing=False) == 1
    assert path_receiver.pending() == [b"WATCHDOG=1"]
    assert _run_loop(wd, 13.0, 23.0, 0.02, advancing=False) == 0
    assert path_receiver.pending() == []
    assert wd.last_tick_s == pytest.approx(2.98)
    # One tick after the stall is enough progress for the next ping.
    wd.tick_advanced(23.0)
    assert wd.maybe_ping(23.01) is True
    assert path_receiver.pending() == [b"WATCHDOG=1"]
    # and nothing more until both the interval passed and the loop advanced again
    assert wd.maybe_ping(24.5) is False  # interval elapsed, but no tick since the ping
    wd = LoopWatchdog(SdNotifier())
    wd.tick_advanced(30.0)
    assert wd.maybe_ping(30.0) is True
    wd.tick_advanced(30.5)
    assert wd.maybe_ping(30.9) is False  # ticked, but the interval has not elapsed
    assert wd.maybe_ping(31.0) is True


def test_loop_watchdog_disabled_without_watchdog_usec(path_receiver: Receiver,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("NOTIFY_SOCKET", path_receiver.notify_socket)
    wd = LoopWatchdog(SdNotifier())
    assert not wd.enabled
    assert _run_loop(wd, 0.0, 3.0, 0.02, advancing=True) == 0
    assert path_receiver.pending() == []


def test_loop_watchdog_uses_its_clock_and_interval_override(
        path_receiver: Receiver, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("NOTIFY_SOCKET", path_receiver.notify_socket)
    now = [100.0]
    wd = LoopWatchdog(SdNotifier(), clock=lambda: now[0], interval_s=0.5)
    wd.tick_advanced()
    assert wd.last_tick_s == 100.0
    assert wd.maybe_ping() is True
    now[0] = 100.4
    wd.tick_advanced()
    assert wd.maybe_ping() is False
    now[0] = 100.5
    assert wd.maybe_ping() is True
    assert path_receiver.pending() == [b"WATCHDOG=1"] * 2


def test_loop_watchdog_failed_send_consumes_progress(tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "late"
    if len(os.fsencode(path)) > _SUN_PATH_MAX:
        pytest.skip("tmp_path too long for an AF_UNIX path")
    monkeypatch.setenv("NOTIFY_SOCKET", str(path))
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")
    wd = LoopWatchdog(SdNotifier())
    wd.tick_advanced(0.0)
    assert wd.maybe_ping(0.0) is False  # nobody listens yet: the send failed, did not raise
    assert wd.pings == 0
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(str(path))
    try:
        rx = Receiver(s, str(path))
        # The manager is back, but the loop has not ticked since the failed ping.
        assert wd.maybe_ping(1.5) is False
        assert rx.pending() == []
        wd.tick_advanced(1.6)
        assert wd.maybe_ping(1.6) is True
        assert rx.pending() == [b"WATCHDOG=1"]
    finally:
        s.close()
