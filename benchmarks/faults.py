"""Every fault once, end to end where it can be: injected, survived, the safe reaction, its
latency and the map points lost. Prints a table and writes benchmarks/results/faults.md.

    .venv/bin/python benchmarks/faults.py [--only NAME ...] [--keep DIR]

The scenarios are the fault-injection tests' own (tests/faults/scenarios.py): the daemon
process against the sim autopilot process over UDP loopback, box world, sim at 3x, with
the drone's reaction timeouts (0.2 s; the tests fly the demo's looser ones). The
latencies are wall-clock, from the injection (the autopilot's own ``fault:`` log line, or
this process's clock for a kill or a filled disk) to the daemon's logged reaction and to
the autopilot's mode change, from the logs' millisecond timestamps: figures of this machine
under its load, not guarantees. Points lost: points the core produced (metrics.json)
minus the points readable in map.ply; after a SIGKILL the core's points are those of a
replay of the recording (``final_flush=False``).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import math
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from faults import scenarios as S  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results" / "faults.md"


def _i2c_garbage() -> S.FaultOutcome:
    """Fault 3 at integration level: the BNO055 driver on the register-level fake bus, read
    through the daemon's ``arms``, with every read corrupted for 3 s (fake clock)."""
    import logging

    from fakes.i2c import FakeClock, make_rig
    from test_imu_arms import D, bno_source, body, sensor_q

    from snamd.daemon import Daemon
    from snamd.daemon_config import daemon_config_from_dict
    from snamd.imu_arms import ArmsConfig
    from snamd.sdnotify import SdNotifier

    o = S.FaultOutcome("I2C garbage (BNO055 reads)", "random bytes / zeros for every read, "
                       "3 s each (fake bus, fake clock)")
    level = body(0.0)
    clock = FakeClock()
    bus, sensors = make_rig(clock)
    for i, s in enumerate(sensors):
        s.set_attitude(sensor_q(level, 0.0, 0.0, D(40.0 * i - 70.0)))
    src = bno_source(clock, bus, ArmsConfig(source="bno055", reinit_backoff_s=0.5))
    fc = daemon_config_from_dict({"daemon": {"mode": "sim"}, "arms": {"source": "bno055"}})

    class _NoLink:
        pass

    d = Daemon(fc, notifier=SdNotifier({}), link=_NoLink(), arm_source=src, clock=clock)
    d.ticker.t0 = clock()
    warnings: list[tuple[float, str]] = []

    class _Catch(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            if record.levelno >= logging.WARNING:
                warnings.append((clock(), record.getMessage()))

    h = _Catch()
    lg = logging.getLogger("snamd.daemon")
    lg.addHandler(h)
    outs: list = []

    def fly(seconds: float) -> None:
        t_end, nxt = clock() + seconds, clock()
        while clock() < t_end:
            wake = src.step()
            if clock() >= nxt:
                outs.append(d.arms(level, clock()))
                nxt += 0.02
            clock.t = max(clock(), min(wake, nxt, t_end))

    try:
        fly(1.5)
        n_before = len(outs)
        t_inj = clock()
        bus.garbage_next(10**6)
        fly(3.0)
        bus._garbage_next = 0
        bus.zeros_next(10**6)
        fly(3.0)
        bus._zeros_next = 0
        fly(3.0)
    finally:
        lg.removeHandler(h)
    bad = [a for a in outs[n_before:] if a is not None
           for v in a.angle_rad if v is not None and abs(math.degrees(v)) > 0.05]
    good = sum(1 for a in outs[n_before:] if a is not None for v in a.angle_rad
               if v is not None)
    stale = [t for t, m in warnings if "stale after" in m]
    o.t_inject, o.t_daemon_reaction = t_inj, (stale[0] if stale else None)
    c = src.health().counters
    o.reaction = (f"{c['reads_failed']} reads rejected (norm/zero), arms stale -> odometry-"
                  f"only, {len(stale)} stale warnings (one per arm per storm); {len(bad)} "
                  f"corrupted angles reached the core, {good} true ones")
    o.survived = not bad and outs[-1] is not None and \
        all(v is not None for v in outs[-1].angle_rad)
    o.extra["latency_note"] = "fake clock"
    return o


def _bad_inputs(tmp: Path) -> S.FaultOutcome:
    """Fault 9: the command line on malformed files: one line each, exit 2."""
    o = S.FaultOutcome("malformed config / world / recording",
                       "bad files to snamd run, sim, demo, replay")
    cases: list[tuple[list[str], bytes]] = []
    cfgs = {"syntax": b"daemon:\n  mode: [sim\n", "type": b"daemon:\n  odom_timeout_s: x\n",
            "range": b"daemon:\n  loop_stall_s: 99\n", "unknown": b"daemon:\n  bogus: 1\n",
            "not-utf8": b"\x00\xff\xfe"}
    worlds = {"syntax": b"name: w\nobstacles: [\n", "empty": b"",
              "type": b"name: w\nstart: x\nobstacles: []\n",
              "unknown": b"name: w\nstart: [0, 0, 0]\nobstacles: []\nwals: []\n",
              "not-utf8": b"\x00\xff\xfe"}
    for k, data in cfgs.items():
        cases.append((["run", "--config", f"cfg-{k}.yaml"], data))
    for k, data in worlds.items():
        for cmd in ("sim", "demo"):
            cases.append(([cmd, "--world", f"world-{k}.yaml", "--out", "o"], data))
    for k, data in {"empty": b"", "garbage": bytes(range(256)) * 8,
                    "magic-garbage": b"\x89MCAP0\r\n" + bytes(range(256)) * 8}.items():
        cases.append((["replay", f"rec-{k}.mcap", "--out", "o"], data))
    ok, failed = 0, []
    for args, data in cases:
        (tmp / args[2]).write_bytes(data)
        r = subprocess.run([sys.executable, "-m", "snamd.cli", *args], cwd=tmp,
                           capture_output=True, text=True, timeout=120,
                           env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
        err = r.stderr.strip().splitlines()
        if r.returncode == 2 and len(err) == 1 and err[0].startswith("snamd: error:"):
            ok += 1
        else:
            failed.append(f"{' '.join(args[:3])}: exit {r.returncode}"
                          + (" with a stack trace" if "Traceback" in r.stderr else ""))
    o.reaction = f"{ok} of {len(cases)} cases a one-line error with exit 2"
    o.survived = not failed
    o.notes += failed
    return o


def _fmt_s(v: float | None) -> str:
    return "-" if v is None else f"{v:.3f} s"


def _row(o: S.FaultOutcome) -> list[str]:
    lat = []
    if o.daemon_latency_s is not None:
        lat.append(f"daemon {_fmt_s(o.daemon_latency_s)}"
                   + (" (fake clock)" if o.extra.get("latency_note") else ""))
    if o.autopilot_latency_s is not None:
        lat.append(f"autopilot {_fmt_s(o.autopilot_latency_s)}")
    if o.points_core is None and o.points_durable is None:
        pts = "n/a"
    else:
        lost = o.points_lost
        pts = f"{lost if lost is not None else '?'} of {o.points_core or '?'} " \
              f"({o.points_durable} in map.ply)"
        if "ply_lost_wall_s" in o.extra and o.extra["ply_lost_wall_s"] is not None:
            pts += f"; the last {o.extra['ply_lost_wall_s']:.2f} s wall"
    rc = "" if o.rc in (0, None) else f" (exit {o.rc})"
    return [o.name, o.injected, ("yes" if o.survived else "NO") + rc, o.reaction,
            ", ".join(lat) or "-", pts]


def table(outcomes: list[S.FaultOutcome]) -> str:
    head = ["fault", "injected (what, when)", "survived", "safe reaction",
            "reaction latency (wall)", "map points lost"]
    return S.outcome_table(head, [_row(o) for o in outcomes], outcomes)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--only", nargs="*", default=None, help="scenario keys to run")
    ap.add_argument("--keep", default=None, help="keep the runs' folders here")
    args = ap.parse_args(argv)
    from snamd.daemon_config import DaemonConfig

    drone = DaemonConfig()          # the latencies a drone would see: its own timeouts
    S.TIMEOUTS.update(odom_timeout_s=drone.odom_timeout_s, loop_stall_s=drone.loop_stall_s)
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="snamd-faults-"))
    work.mkdir(parents=True, exist_ok=True)

    def full(key: str, **kw) -> Callable[[], S.FaultOutcome]:
        def run() -> S.FaultOutcome:
            d, why = S.tmpfs(kw.pop("size_kib"))
            if d is None:
                return S.FaultOutcome("disk full", f"skipped: {why}")
            try:
                return S.disk_full(work / key, d, **kw)
            finally:
                S.umount(d)
        return run

    plan: dict[str, Callable[[], S.FaultOutcome]] = {
        "arm_one": lambda: S.arm_fault(work / "arm_one", "one arm IMU dead", "arm_dead 2 3600",
                                       r"WARNING +snamd\.daemon: arm sensors: .*arm 2\b"),
        "arm_all_nan": lambda: S.arm_fault(work / "arm_all", "all four arm IMUs dead (NaN)",
                                           "arm_dead all 3600",
                                           r"WARNING +snamd\.daemon: arm sensors: "),
        "arm_feed_lost": lambda: S.arm_fault(work / "arm_feed", "arm feed lost (all four)",
                                             "silence 3600 arms",
                                             r"WARNING +snamd\.daemon: arm sensors: arm "
                                             r"feed: no packet"),
        "arm_garbage": lambda: S.arm_fault(work / "arm_garbage", "arm feed garbage",
                                           "arm_garbage 3600",
                                           r"WARNING +snamd\.daemon: arm sensors: arm feed: "
                                           r"no packet"),
        "i2c_garbage": _i2c_garbage,
        "frozen": lambda: S.odometry_fault(work / "frozen", "odometry frozen", "freeze 6",
                                           r"odometry frozen for more than"),
        "nan_short": lambda: S.nan_burst(work / "nan_short"),
        "nan_long": lambda: S.odometry_fault(work / "nan_long", "NaN odometry, long",
                                             "nan 9", r"odometry non-finite for more than"),
        "silent": lambda: S.odometry_fault(work / "silent", "MAVLink silent 3 s",
                                           "silence 9 mavlink", r"odometry stale for more than"),
        "disk_fills": full("disk_fills", size_kib=256),
        "disk_filled": full("disk_filled", size_kib=1024, fill_at_s=10.0),
        "sigkill": lambda: S.sigkill(work / "sigkill"),
        "bad_inputs": lambda: _bad_inputs(work),
    }
    keys = args.only or list(plan)
    outcomes = []
    wall0 = time.monotonic()
    for k in keys:
        t0 = time.monotonic()
        print(f"-- {k} ...", flush=True)
        try:
            o = plan[k]()
        except Exception as e:  # a scenario that breaks is a result too
            o = S.FaultOutcome(k, "?", reaction=f"scenario error: {type(e).__name__}: {e}")
        print(f"   {'survived' if o.survived else 'NOT survived'}: {o.reaction} "
              f"({time.monotonic() - t0:.0f} s)", flush=True)
        outcomes.append(o)
    text = table(outcomes)
    print()
    print(text)
    stamp = _dt.datetime.now().strftime("%Y-%m-%d %H:%M")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(
        "# Fault injection: what the daemon survives\n\n"
        f"`benchmarks/faults.py`, {stamp}, {platform.node()} ({platform.processor() or '?'}, "
        f"Python {platform.python_version()}); box world, sim autopilot at {S.SPEED:g}x, "
        f"{time.monotonic() - wall0:.0f} s in all. Latencies are wall-clock from the "
        "injection to the daemon's logged reaction and to the autopilot's mode change "
        "(log timestamps, ms).\n\n" + text + "\n")
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    print(f"\nwritten to {RESULTS.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
