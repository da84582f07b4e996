"""The daemon's control loop under a real end-to-end run: jitter and CPU share.

Runs ``snamd demo`` machinery (the sim autopilot and the daemon as separate processes over
MAVLink on UDP loopback) in real time for ``--duration`` seconds of mission (60 by
default) and prints the daemon's own loop figures from its metrics.json:

* loop period jitter: how late each 50 Hz tick woke against its schedule t0 + k*period
  (p50 / p99 / max), and ticks that overran a whole period;
* how long the core step and the setpoint hand-off to MAVSDK took;
* the daemon process's CPU time over the mission divided by its wall time (all of its
  threads: the loop, MAVSDK's, the writers), as a share of one core.

Targets (issue 4): p99 jitter <= 2 ms, CPU <= 15 % of one core. This machine has 2 cores
and runs the simulated autopilot (physics + MAVLink) beside the daemon; the figures are
what was measured, loaded or not, so run it on a quiet machine. To separate the daemon's
own jitter from the machine's, a bare timer loop (50 Hz ``time.sleep`` to absolute
deadlines, nothing else) is measured for 20 s just before each run: on a virtual machine
whose host deschedules its vCPUs, that baseline alone can exceed the target.

    .venv/bin/python benchmarks/bench_daemon.py [--duration 60] [--world box] [--runs 1]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sim_bridge.demo import DemoRun  # noqa: E402


def timer_baseline(seconds: float = 20.0, period_s: float = 0.02) -> dict[str, float]:
    """Lateness of a bare 50 Hz sleep-until loop: the machine's own scheduling jitter."""
    import time

    import numpy as np

    late = []
    t0 = time.monotonic()
    for k in range(1, int(seconds / period_s)):
        target = t0 + k * period_s
        d = target - time.monotonic()
        if d > 0:
            time.sleep(d)
        late.append(time.monotonic() - target)
    a = np.abs(np.asarray(late)) * 1e3
    return {"base_p50_ms": float(np.percentile(a, 50)),
            "base_p99_ms": float(np.percentile(a, 99)), "base_max_ms": float(a.max())}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=60.0, help="mission seconds")
    ap.add_argument("--world", default="slot_guard",
                    help="a world whose mission lasts the whole duration (default slot_guard)")
    ap.add_argument("--runs", type=int, default=1)
    a = ap.parse_args(argv)
    rows = []
    for i in range(a.runs):
        base = timer_baseline()
        with tempfile.TemporaryDirectory() as tmp:
            run = DemoRun(a.world, Path(tmp) / "bench", speed=1.0, max_time_s=a.duration,
                          quiet=True)
            run.start()
            rc = run.wait(a.duration + 120.0)
            if rc != 0:
                print("\n".join(run.lines[-20:]))
                print(f"run {i}: the daemon exited with {rc}", file=sys.stderr)
                return 1
            m = json.loads((run.out / "metrics.json").read_text())
            loop = m["loop"]
            loop["flight_time_s"] = m["flight_time_s"]
            loop["end_reason"] = m["end_reason"]
            loop.update(base)
            rows.append(loop)
    print(f"bench_daemon: {a.world}, {a.duration:g} s missions at 1x, {a.runs} run(s)")
    keys = [("base_p50_ms", "bare timer loop jitter p50, ms (the machine)", "{:.2f}"),
            ("base_p99_ms", "bare timer loop jitter p99, ms (the machine)", "{:.2f}"),
            ("base_max_ms", "bare timer loop jitter max, ms (the machine)", "{:.2f}"),
            ("flight_time_s", "mission time, s", "{:.1f}"), ("ticks", "ticks", "{:d}"),
            ("jitter_p50_ms", "jitter p50, ms", "{:.2f}"),
            ("jitter_p99_ms", "jitter p99, ms (target <= 2)", "{:.2f}"),
            ("jitter_max_ms", "jitter max, ms", "{:.2f}"),
            ("overruns", "ticks later than one period", "{:d}"),
            ("core_step_p50_ms", "core step p50, ms", "{:.3f}"),
            ("core_step_p99_ms", "core step p99, ms", "{:.3f}"),
            ("setpoint_send_p99_ms", "setpoint hand-off p99, ms", "{:.3f}"),
            ("gc_collections", "garbage collections in the mission", "{:d}"),
            ("gc_pause_max_ms", "longest collection, ms", "{:.2f}"),
            ("cpu_share_of_one_core", "daemon CPU, share of one core (target <= 0.15)",
             "{:.3f}"),
            ("end_reason", "end reason", "{}")]
    for k, label, fmt in keys:
        vals = [fmt.format(r[k]) if r.get(k) is not None else "-" for r in rows]
        print(f"  {label:<50} {'  '.join(vals)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
