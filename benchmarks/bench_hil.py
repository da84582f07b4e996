"""PX4 SITL over our HIL physics: its speed, and how good PX4's estimate is against the truth.

    .venv/bin/python benchmarks/bench_hil.py [--position vision|gps] [--hover-s 20]

PX4 and the physics alone, unpaced (``HilRun(real_time=False)``, no daemon): PX4 boots on
our feed, a MAVSDK link arms it and has PX4 take off to 1 m and hold; printed are the
simulated seconds per wall second on the ground and in the air. Meanwhile a second MAVLink
link on PX4's ground-station port records LOCAL_POSITION_NED, whose ``time_boot_ms`` is
PX4's lockstep clock, i.e. our simulated time: each sample is held against the physics'
truth at that instant. Printed per horizontal axis: the estimate's bias and noise
(position, velocity) while hovering, and the delays that best line the estimated position
and velocity up with the true ones over the whole flight. These are the levels the
lock-step simulator's sensors (sim_bridge.sim_config.SensorConfig) are compared with.

With the daemon the physics is paced to real time; ``snamd demo --autopilot px4`` writes
the speed it held into metrics.json (``hil_speed``).
"""

from __future__ import annotations

import argparse
import asyncio
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pymavlink import mavutil  # noqa: E402

from sim_bridge.px4.hil import HilRun  # noqa: E402
from sim_bridge.px4.launcher import READY_FOR_TAKEOFF, find_build, why_no_build  # noqa: E402
from snamd.mavlink_io import MavlinkLink, Mode  # noqa: E402


class GcsRecorder:
    """A ground station on PX4's GCS port (18570 + N): heartbeats out, LOCAL_POSITION_NED
    in, as (t_s on PX4's clock, north, east, down, v_n, v_e, v_d)."""

    def __init__(self, instance: int):
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{18570 + instance}",
                                               source_system=255, source_component=190)
        self.samples: list[tuple[float, ...]] = []
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=f, daemon=True)
                         for f in (self._beat, self._read)]
        for t in self._threads:
            t.start()

    def _beat(self) -> None:
        while not self._stop.wait(0.5):
            self.conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS,
                                         mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def _read(self) -> None:
        while not self._stop.is_set():
            m = self.conn.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=0.5)
            if m is not None:
                self.samples.append((m.time_boot_ms * 1e-3, m.x, m.y, m.z, m.vx, m.vy, m.vz))

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(2.0)
        self.conn.close()


def estimate_errors(est: np.ndarray, truth: np.ndarray, airborne_t0: float,
                    hover_t0: float) -> dict[str, float]:
    """Bias and noise (std) of the estimate per horizontal axis while hovering (t >=
    ``hover_t0``), and the delays of position and velocity over the flight (t >=
    ``airborne_t0``: the climb to the hover height is the motion they are read from)."""
    t_true = truth[:, 0]
    out: dict[str, float] = {}

    def at(t: np.ndarray, col: int) -> np.ndarray:
        return np.interp(t, t_true, truth[:, col])

    hover = est[est[:, 0] >= hover_t0]
    for name, col in (("north", 1), ("east", 2)):
        e = hover[:, col] - at(hover[:, 0], col)
        out[f"pos_{name}_bias_mm"] = 1e3 * float(e.mean())
        out[f"pos_{name}_sigma_mm"] = 1e3 * float(e.std())
        ev = hover[:, col + 3] - at(hover[:, 0], col + 3)
        out[f"vel_{name}_bias_mm_s"] = 1e3 * float(ev.mean())
        out[f"vel_{name}_sigma_mm_s"] = 1e3 * float(ev.std())
    fl = est[est[:, 0] >= airborne_t0]
    lags = np.arange(0.0, 0.2001, 0.002)
    for name, cols in (("pos", (1, 2, 3)), ("vel", (4, 5, 6))):
        cost = [float(np.mean((fl[:, cols[0]:cols[-1] + 1]
                               - np.stack([at(fl[:, 0] - lag, c) for c in cols], 1)) ** 2))
                for lag in lags]
        out[f"{name}_delay_ms"] = 1e3 * float(lags[int(np.argmin(cost))])
    out["samples"] = float(len(hover))
    return out


async def _fly(run: HilRun, hover_s: float, marks: dict[str, float]) -> None:
    link = MavlinkLink(run.px4.companion_url)
    try:
        await link.connect(20.0)
        await link.start_telemetry()
        await link.arm(ready_timeout_s=60.0)
        marks["armed_sim_s"] = run.sim.state.t_s
        await link.takeoff(1.0)
        t_end = time.monotonic() + 60.0
        while time.monotonic() < t_end and not (
                link.tel.mode is Mode.HOLD and run.sim.state.pos_ned_m[2] < -0.95):
            await asyncio.sleep(0.05)
        marks["hover_sim_s"] = run.sim.state.t_s + 2.0          # settled
        s0, w0 = run.sim.state.t_s, time.monotonic()
        while run.sim.state.t_s < s0 + hover_s:
            await asyncio.sleep(0.05)
        marks["air_speed"] = (run.sim.state.t_s - s0) / (time.monotonic() - w0)
    finally:
        await link.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--position", choices=("vision", "gps"), default="vision")
    ap.add_argument("--hover-s", type=float, default=20.0, help="simulated seconds of hover")
    args = ap.parse_args(argv)
    build = find_build()
    if build is None:
        print(why_no_build())
        return 1
    marks: dict[str, float] = {}
    with HilRun(build, real_time=False, position=args.position, record_truth=True) as run:
        run.px4.wait_for(READY_FOR_TAKEOFF, 120.0)
        s0, w0 = run.sim.state.t_s, time.monotonic()
        time.sleep(5.0)
        ground_speed = (run.sim.state.t_s - s0) / (time.monotonic() - w0)
        gcs = GcsRecorder(run.px4.instance)
        try:
            asyncio.run(_fly(run, args.hover_s, marks))
        finally:
            gcs.close()
        truth = np.array(run.sim.truth, float)
        if run.error is not None:
            raise run.error
    est = np.array(gcs.samples, float)
    err = estimate_errors(est, truth, marks["armed_sim_s"], marks["hover_sim_s"])
    print(f"PX4 v1.15 SITL + HIL physics, no daemon, unpaced; position from {args.position}")
    print(f"  speed on the ground  {ground_speed:5.2f} simulated s per wall s")
    print(f"  speed in the air     {marks['air_speed']:5.2f} simulated s per wall s")
    print(f"PX4's LOCAL_POSITION_NED against the truth ({int(err.pop('samples'))} samples "
          f"in {args.hover_s:g} s of hover)")
    for k, v in err.items():
        print(f"  {k:22s} {v:8.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
