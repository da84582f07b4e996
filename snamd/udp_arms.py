"""The simulator's arm-angle feed, received over UDP: the sim's arm-angle source.

The datagram is :mod:`snamd.arm_packet`'s (the sender encodes with the same module).
"""

from __future__ import annotations

import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

from .arm_packet import N_ARMS, SEQ_MOD, ArmPacketError, decode_arm_packet
from .frames import wrap_pi_closed
from .imu_arms import (
    ArmEventLog,
    ArmHealth,
    ArmsConfig,
    ArmSourceError,
    ArmStatus,
    Quat,
    oserror_text,
)
from .types import ArmAngles, MissionEvent


class UdpArmSource(ArmEventLog):
    """The simulator's arm feed (one datagram per sample) received by a worker thread.

    Angles are already relative to the body, so ``body_q_wb`` is not used. A datagram
    whose seq is not newer than the last one (modulo 2^32) is dropped, unless the feed has
    been silent for ``stale_after_s`` (the sender restarted).
    """

    source_name = "udp"

    def __init__(self, cfg: ArmsConfig, n_arms: int = 4, *,
                 monotonic: Callable[[], float] = time.monotonic) -> None:
        if n_arms != N_ARMS:
            raise ArmSourceError(f"arms: the arm feed carries {N_ARMS} arms, the vehicle has "
                                 f"{n_arms}")
        self.cfg = cfg
        self.n_arms = n_arms
        self._mono = monotonic
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._events: deque[MissionEvent] = deque(maxlen=1000)
        self._last: tuple[float, int, tuple[float | None, ...]] | None = None  # t_rx, seq, a
        self._reported: set[str] = set()
        self._stale_flag = False
        self._dead_arms: frozenset[int] = frozenset()
        self._nan_since: dict[int, float] = {}
        self.counters: dict[str, int] = {"packets_ok": 0, "out_of_order": 0, "length": 0,
                                         "magic": 0, "version": 0, "n_arms": 0, "value": 0,
                                         "restarts": 0}
        self._last_error = ""
        self._peer: Any = None

    def start(self) -> None:
        addr = (self.cfg.udp_host, self.cfg.udp_port)
        try:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.bind(addr)
            sock.settimeout(0.1)
        except OSError as e:
            raise ArmSourceError(f"arms: cannot receive the arm feed on {addr[0]}:{addr[1]} "
                                 f"({e.strerror or e}); check arms.udp_host/udp_port") from None
        self._sock = sock
        self._thread = threading.Thread(target=self._run, name="snamd-arm-feed", daemon=True)
        self._thread.start()

    @property
    def address(self) -> tuple[str, int]:
        """The bound address (useful with udp_port from a free-port search in tests)."""
        assert self._sock is not None
        return self._sock.getsockname()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def _run(self) -> None:
        assert self._sock is not None
        while not self._stop.is_set():
            try:
                data, peer = self._sock.recvfrom(2048)
            except TimeoutError:
                continue
            except OSError as e:
                if self._stop.is_set():
                    return
                self._fault_once("recv", f"arm feed: receive error {oserror_text(e)}; retrying")
                self._stop.wait(0.05)
                continue
            self.feed(data, peer)

    def feed(self, data: bytes, peer: Any = None) -> None:
        """Handle one datagram (the worker calls this; tests may too)."""
        t_rx = self._mono()
        try:
            pkt = decode_arm_packet(data)
        except ArmPacketError as e:
            with self._lock:
                self.counters[e.kind] += 1
                self._last_error = f"malformed packet: {e}"
            self._fault_once(e.kind, f"arm feed: dropped a malformed packet ({e}); further "
                             "ones are only counted (health().counters)")
            return
        seq_no = pkt.seq
        angles = tuple(None if a is None else wrap_pi_closed(a) for a in pkt.angle_rad)
        with self._lock:
            last = self._last
            if last is not None:
                diff = (seq_no - last[1]) % SEQ_MOD
                if not 0 < diff < SEQ_MOD // 2:
                    if t_rx - last[0] <= self.cfg.stale_after_s:
                        self.counters["out_of_order"] += 1
                        return
                    self.counters["restarts"] += 1
            self._last = (t_rx, seq_no, angles)
            self.counters["packets_ok"] += 1
            first = last is None
        if first or peer != self._peer:
            self._peer = peer
            self._event(f"arm feed: receiving from {peer[0]}:{peer[1]}" if peer else
                        "arm feed: receiving")

    def latest(self, body_q_wb: Quat | None, now_s: float) -> ArmAngles | None:
        with self._lock:
            last = self._last
        if last is None:
            return None
        t_rx, _, angles = last
        if now_s - t_rx > self.cfg.stale_after_s:
            if not self._stale_flag:
                self._stale_flag = True
                self._fault(f"arm feed: no packet for {now_s - t_rx:.2f} s; the wrench "
                            "estimator degrades to odometry-only")
            return None
        if self._stale_flag:
            self._stale_flag = False
            self._event("arm feed: back")
        self._note_dead_arms(angles, t_rx)
        if all(a is None for a in angles):
            return None
        return ArmAngles(t_s=t_rx, angle_rad=angles)

    def _note_dead_arms(self, angles: tuple[float | None, ...], t_rx: float) -> None:
        """The feed marks a dead sensor NaN: one warning when an arm has been NaN for
        ``stale_after_s`` (a single dropped sample is not a dead sensor), one when it is
        back, as the BNO055 source does, so a dead arm is never silent."""
        for i, a in enumerate(angles):
            if a is None:
                self._nan_since.setdefault(i, t_rx)
            else:
                self._nan_since.pop(i, None)
        dead = frozenset(i for i, t0 in self._nan_since.items()
                         if t_rx - t0 >= self.cfg.stale_after_s) | \
            (self._dead_arms & frozenset(self._nan_since))
        if dead == self._dead_arms:
            return
        if len(dead) == self.n_arms and not self._dead_arms:    # all at once: one line
            self._fault("all arm IMUs stale (no valid angle in the feed): the wrench "
                        "estimator runs on odometry only")
        else:
            for i in sorted(dead - self._dead_arms):
                self._fault(f"arm {i} (udp): stale (no valid angle in the feed); the wrench "
                            "estimator degrades to odometry-only for it")
            if len(dead) == self.n_arms and len(self._dead_arms) < self.n_arms:
                self._fault("all arm IMUs stale: the wrench estimator runs on odometry only")
        for i in sorted(self._dead_arms - dead):
            self._event(f"arm {i} (udp): recovered")
        self._dead_arms = dead

    def health(self) -> ArmHealth:
        now = self._mono()
        with self._lock:
            last = self._last
            counters = dict(self.counters)
            err = self._last_error
        fresh = last is not None and now - last[0] <= self.cfg.stale_after_s
        if last is None:
            err = err or "no packet yet"
        arms = tuple(ArmStatus(i, f"arm {i} (udp)",
                               bool(fresh and last is not None and last[2][i] is not None),
                               0, 0, None, err) for i in range(self.n_arms))
        return ArmHealth(self.source_name, arms, counters)
