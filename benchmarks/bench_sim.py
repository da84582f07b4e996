"""Real-time factor of the full lock-step stack on the box world, for the whole mission.

One ``sim_bridge.mission.run_sim`` call, as ``snamd sim --world box`` flies it: the 1 s
calibration hover, then physics (MuJoCo, 2 ms) + emulated autopilot + sensors + Core.step
(wrench estimation, state machine, control, mapping) at 50 Hz + the writers (map.ply,
trajectory.csv), to loop closure (or the time limit), then the ground-truth metrics and
metrics.json (map.png only with ``--png``). Module imports are done before the clock
starts (the first import of scipy through filterpy alone takes about a second).

``Core.step`` is wrapped with a timer (time.perf_counter_ns; one call per 20 ms tick, so
the wrapper costs nothing measurable), and so is the post-mission metrics computation.
Printed: simulated seconds (mission + calibration hover), wall seconds, the real-time
factor (simulated / wall) and the share of the wall time spent in Core.step; also the
factor of the mission loop alone (without the post-mission metrics and plot).

``--breakdown`` flies the mission a second time with timers on the physics step, the
autopilot, the sensors and the writers too (about 35,000 calls each; those timers cost a
few per cent, so the headline figures come from the first run).

Usage: .venv/bin/python benchmarks/bench_sim.py [--world box] [--profile snamd] [--seed 0]
       [--repeat 1] [--png] [--breakdown] [--strict]
Target: real-time factor >= 20x (--strict exits 1 when missed).
"""

from __future__ import annotations

import argparse
import functools
import statistics
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import sim_bridge.autopilot
import sim_bridge.mission
import sim_bridge.physics
import sim_bridge.plant
import sim_bridge.sensors
import snamd.core
import snamd.map_writer
import snamd.mission_log
import snamd.wrench  # noqa: F401  - imported up front: filterpy/scipy take ~1 s to import
from sim_bridge.worlds import load_world
from snamd.config import load_config

TARGET_RTF = 20.0
CALIBRATION_S = 1.0   # run_sim's default calibration hover


class Timers:
    def __init__(self) -> None:
        self.ns: dict[str, int] = defaultdict(int)
        self.calls: dict[str, int] = defaultdict(int)
        self.samples: dict[str, list[int]] = defaultdict(list)

    def wrap(self, name: str, fn: Callable, keep_samples: bool = False) -> Callable:
        ns, calls, samples = self.ns, self.calls, self.samples

        @functools.wraps(fn)
        def timed(*a: Any, **k: Any) -> Any:
            t0 = time.perf_counter_ns()
            try:
                return fn(*a, **k)
            finally:
                dt = time.perf_counter_ns() - t0
                ns[name] += dt
                calls[name] += 1
                if keep_samples:
                    samples[name].append(dt)
        return timed


@contextmanager
def patched(targets: list[tuple[Any, str, str, bool]], timers: Timers) -> Iterator[None]:
    """Temporarily replace ``owner.attr`` by a timed wrapper (label, keep samples)."""
    saved = []
    try:
        for owner, attr, label, keep in targets:
            raw = vars(owner).get(attr) if isinstance(owner, type) else None
            orig = getattr(owner, attr)
            saved.append((owner, attr, raw if raw is not None else orig))
            timed = timers.wrap(label, orig, keep)
            setattr(owner, attr, staticmethod(timed) if isinstance(raw, staticmethod)
                    else timed)
        yield
    finally:
        for owner, attr, orig in reversed(saved):
            setattr(owner, attr, orig)


def fly(world, cfg, seed: int, png: bool, out_dir: Path,
        extra: list[tuple[Any, str, str, bool]]) -> tuple[Any, float, Timers]:
    timers = Timers()
    targets = [(snamd.core.Core, "step", "Core.step", True),
               (sim_bridge.mission, "compute_mission_metrics", "metrics", False),
               (sim_bridge.mission, "write_plot", "map.png", False), *extra]
    with patched(targets, timers):
        t0 = time.perf_counter()
        res = sim_bridge.mission.run_sim(world, cfg, out_dir, seed=seed, write_png=png,
                                         calibration_s=CALIBRATION_S)
        wall = time.perf_counter() - t0
    return res, wall, timers


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--world", default="box")
    ap.add_argument("--profile", choices=("snamd", "thesis"), default="snamd")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=1, help="fly it N times, report each")
    ap.add_argument("--png", action="store_true", help="also write map.png (matplotlib)")
    ap.add_argument("--breakdown", action="store_true",
                    help="one more run with timers on every component")
    ap.add_argument("--strict", action="store_true", help=f"exit 1 below {TARGET_RTF:g}x")
    args = ap.parse_args(argv)

    world = load_world(args.world)
    cfg = load_config(None, args.profile)
    rtfs: list[float] = []
    with tempfile.TemporaryDirectory(prefix="bench_sim_") as tmp:
        for k in range(max(1, args.repeat)):
            res, wall, tm = fly(world, cfg, args.seed, args.png, Path(tmp) / f"run{k}", [])
            flown = float(res.metrics["flight_time_s"] or 0.0)
            sim_s = flown + CALIBRATION_S
            core_s = tm.ns["Core.step"] / 1e9
            post_s = (tm.ns["metrics"] + tm.ns["map.png"]) / 1e9
            loop_s = wall - post_s
            rtf = sim_s / wall
            rtfs.append(rtf)
            steps = sorted(tm.samples["Core.step"])
            p50 = steps[len(steps) // 2] / 1e3 if steps else float("nan")
            p99 = steps[min(len(steps) - 1, int(0.99 * len(steps)))] / 1e3 if steps \
                else float("nan")
            end = res.end_reason.value if res.end_reason else "-"
            print(f"world {world.name}, profile {cfg.profile}, seed {args.seed}, run {k + 1}: "
                  f"end {end}, {res.metrics['map']['points']} map points")
            print(f"  sim seconds        {sim_s:8.2f} s  ({flown:.2f} s mission + "
                  f"{CALIBRATION_S:g} s calibration hover)")
            print(f"  wall seconds       {wall:8.2f} s  (mission loop {loop_s:.2f} s + "
                  f"metrics{' + map.png' if args.png else ''} {post_s:.2f} s)")
            print(f"  real-time factor   {rtf:8.1f} x  (mission loop alone "
                  f"{sim_s / loop_s:.1f} x; target >= {TARGET_RTF:g} x: "
                  f"{'met' if rtf >= TARGET_RTF else 'MISSED'})")
            print(f"  Core.step          {core_s:8.2f} s  = {100 * core_s / wall:.1f} % of the "
                  f"wall time ({tm.calls['Core.step']} ticks, p50 {p50:.0f} us, "
                  f"p99 {p99:.0f} us)")

        if args.breakdown:
            extra = [
                (sim_bridge.physics.XplorerSim, "step", "physics step", False),
                (sim_bridge.physics.XplorerSim, "state", "physics state()", False),
                (sim_bridge.autopilot.EmulatedAutopilot, "update", "autopilot", False),
                (sim_bridge.plant, "attitude_quaternion", "autopilot", False),
                (sim_bridge.sensors.Sensors, "odometry", "sensors", False),
                (sim_bridge.sensors.Sensors, "arm_angles", "sensors", False),
                (snamd.map_writer.PlyMapWriter, "add_points", "writers", False),
                (snamd.mission_log.TrajectoryLog, "add", "writers", False),
            ]
            res, wall, tm = fly(world, cfg, args.seed, args.png, Path(tmp) / "breakdown",
                                extra)
            print(f"breakdown (timers on every component: wall {wall:.2f} s)")
            accounted = 0
            for label in ("physics step", "physics state()", "autopilot", "sensors",
                          "Core.step", "writers", "metrics", "map.png"):
                if tm.calls[label] == 0:
                    continue
                accounted += tm.ns[label]
                print(f"  {label:<16} {tm.ns[label] / 1e9:7.2f} s  "
                      f"{100 * tm.ns[label] / 1e9 / wall:5.1f} %  ({tm.calls[label]} calls)")
            rest = wall - accounted / 1e9
            print(f"  {'rest (runner)':<16} {rest:7.2f} s  {100 * rest / wall:5.1f} %")

    if len(rtfs) > 1:
        print(f"real-time factor over {len(rtfs)} runs: median {statistics.median(rtfs):.1f} x, "
              f"min {min(rtfs):.1f} x")
    if args.strict and statistics.median(rtfs) < TARGET_RTF:
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
