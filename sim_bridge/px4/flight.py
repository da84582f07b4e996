"""One snamd mission against real PX4 SITL: PX4 started, the daemon flown, both ended.

``fly(build, out)`` starts PX4 with :class:`sim_bridge.px4.launcher.Px4Sitl` (its SIH
physics; ``backend="hil"``: our physics behind ``simulator_mavlink``), runs
``snamd run`` in sim mode on PX4's companion port (the daemon arms once PX4 is ready, takes
off, enters OFFBOARD and flies the mission), waits for the daemon to end, then stops PX4.
SIH has no walls and no arms: its mission is the empty world's (``arms.source: none``, the
force estimate from PX4's own odometry). Over HIL the world's walls push on the guards and
the arms' angles reach the daemon on their UDP feed (``arms.source: udp``), as in the
lock-step simulator. Either is flown until ``max_time_s``.

:func:`free_air_force` reads the daemon's trajectory.csv: the magnitude of the filtered
force estimate while nothing can be touched, against f_0 (``thresholds.f_contact_n``).
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from snamd.types import State

from ..log_times import first_time
from ..worlds import load_world
from .hil import HilRun
from .launcher import READY_FOR_TAKEOFF, STARTUP_DONE, Px4Sitl

# a simulation shares the machine with everything else: the demo's tolerances, not the
# drone's 0.2 s (sim_bridge.demo keeps the same figures)
ODOM_TIMEOUT_S = 0.5
LOOP_STALL_S = 0.35
# the states the FSM enters only on a contact (trajectory.csv's state_name)
CONTACT_STATES = (State.TACTILE_TURNING.name, State.TACTILE_TRAVERSAL.name, State.RECOVER.name)


def px4_daemon_config(companion_url: str, *, max_time_s: float,
                      user: dict[str, Any] | None = None,
                      arm_feed: tuple[str, int] | None = None) -> dict[str, Any]:
    """The daemon's config for a PX4 flight: sim mode on PX4's companion link, the arms
    read from ``arm_feed`` (none without one), the mission bounded in time."""
    data = dict(user or {})
    d = dict(data.get("daemon") or {})
    d.setdefault("odom_timeout_s", ODOM_TIMEOUT_S)
    d.setdefault("loop_stall_s", LOOP_STALL_S)
    d.setdefault("local_position_timeout_s", 120.0)    # EKF2 aligns ~35 s after boot
    d.setdefault("arm_ready_timeout_s", 120.0)         # SIH: 2-50 s more to its checks
    d.update({"mode": "sim", "connection": companion_url, "time_scale": 1.0})
    data["daemon"] = d
    data["arms"] = ({"source": "none"} if arm_feed is None else
                    {"source": "udp", "udp_host": arm_feed[0], "udp_port": arm_feed[1]})
    m = dict(data.get("mission") or {})
    m["max_time_s"] = float(max_time_s)
    data["mission"] = m
    return data


@dataclass
class FlightResult:
    rc: int | None
    out: Path
    px4_ready_s: float | None          # launch -> "Ready for takeoff!" (None: not seen)
    daemon_lines: list[str] = field(default_factory=list)
    px4_lines: list[str] = field(default_factory=list)
    px4_rc: int | None = None
    hil_sim_s: float | None = None      # HIL: simulated seconds stepped ...
    hil_wall_s: float | None = None     # ... in this many wall seconds
    during_error: BaseException | None = None    # what ``fly(during=...)`` raised


@dataclass
class FlightHandle:
    """What ``fly(during=...)`` acts on while the mission flies (a fault injected, PX4
    watched): PX4 (its console, its log), our HIL physics (None over SIH), the daemon's
    process and its output so far (a list that grows; wall-clock time stamps)."""

    px4: Px4Sitl
    hil: HilRun | None
    daemon: subprocess.Popen
    daemon_lines: list[str]
    out: Path


def fly(build: Path, out: Path, *, backend: str = "sih", max_time_s: float = 30.0,
        timeout_s: float = 300.0, user_config: dict[str, Any] | None = None,
        quiet: bool = True, world: str | None = None,
        stop: threading.Event | None = None, position: str = "vision",
        during: Callable[[FlightHandle], None] | None = None) -> FlightResult:
    """PX4 + ``snamd run``; PX4 (and our HIL physics) stopped whatever happens.

    ``backend``: "sih" (PX4's own physics) or "hil" (sim_bridge.px4.hil's, in real time,
    with ``world``'s obstacles against the guards; ``position``: what EKF2 fuses, "vision"
    (motion capture as external vision) or "gps", :data:`sim_bridge.px4.hil.POSITION_SOURCES`).
    ``stop`` set: SIGTERM to the daemon (it holds and writes its files), then PX4 is
    stopped. ``during``: called with a :class:`FlightHandle` on a thread of its own once the
    daemon has started; PX4 is stopped only after it returns (waited for until
    ``timeout_s``), so what PX4 does once the daemon is gone can be watched; what it raised
    is :attr:`FlightResult.during_error`."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    hil: HilRun | None = None
    if backend == "hil":
        hil = HilRun(build, real_time=True, world=load_world(world) if world else None,
                     arm_feed=True, position=position).start()
        px4, stop_px4 = hil.px4, hil.stop
        arm_feed = hil.arm_feed_addr
    elif backend == "sih" and world is None:
        px4 = Px4Sitl(build).start()
        stop_px4 = px4.stop
        arm_feed = None
    else:
        raise ValueError(f"backend {backend!r}: 'sih' (no world) or 'hil'")
    dm = None
    lines: list[str] = []
    ready = None
    hook: threading.Thread | None = None
    hook_error: list[BaseException] = []
    try:
        px4.wait_for(STARTUP_DONE, 60.0)
        cfg = px4_daemon_config(px4.companion_url, max_time_s=max_time_s, user=user_config,
                                arm_feed=arm_feed)
        cfg_path = out / "daemon.yaml"
        cfg_path.write_text(yaml.safe_dump(cfg, sort_keys=False))
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        dm = subprocess.Popen([sys.executable, "-m", "snamd.cli", "run", "--config",
                               str(cfg_path), "--mission-dir", str(out)],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env,
                              process_group=0)
        t_end = time.monotonic() + timeout_s
        assert dm.stdout is not None
        if stop is not None:
            def pass_stop(p=dm) -> None:
                while p.poll() is None:
                    if stop.wait(0.2):
                        with contextlib.suppress(ProcessLookupError):
                            p.send_signal(signal.SIGTERM)
                        return
            threading.Thread(target=pass_stop, daemon=True).start()
        if during is not None:
            handle, act = FlightHandle(px4, hil, dm, lines, out), during

            def run_during() -> None:
                try:
                    act(handle)
                except BaseException as e:      # handed back in the result
                    hook_error.append(e)
            hook = threading.Thread(target=run_during, daemon=True, name="fly-during")
            hook.start()
        for raw in dm.stdout:
            line = raw.decode(errors="replace").rstrip()
            lines.append(line)
            if not quiet:
                print(line, flush=True)
            if time.monotonic() > t_end:
                break
        try:
            rc = dm.wait(max(1.0, t_end - time.monotonic()))
        except subprocess.TimeoutExpired:
            dm.terminate()
            rc = dm.wait(15.0)
        if hook is not None:
            hook.join(max(1.0, t_end - time.monotonic()))
        ready = px4.first(READY_FOR_TAKEOFF)
    finally:
        if dm is not None and dm.poll() is None:
            dm.kill()
            dm.wait(5.0)
        px4_rc = stop_px4()
        (out / "px4.log").write_text("\n".join(px4.log_lines) + "\n")
        (out / "daemon.log.txt").write_text("\n".join(lines) + "\n")
    sim = hil.sim if backend == "hil" else None
    return FlightResult(rc, out, ready, lines, list(px4.log_lines), px4_rc,
                        None if sim is None else sim.stats.sim_s,
                        None if sim is None else sim.stats.wall_s,
                        hook_error[0] if hook_error else None)


SIH_TRUTH_TOPIC = "vehicle_local_position_groundtruth"
_TRUTH_KEYS = ("x", "y", "z", "vx", "vy", "vz")       # m, m/s (local NED)
_TRUTH_FIELD = re.compile(rf"^\s*({'|'.join(_TRUTH_KEYS)}): (-?[0-9.]+|nan)$", re.M)


def sih_truth(px4: Px4Sitl) -> dict[str, float] | None:
    """SIH's ground truth now (local NED, m and m/s; ``z`` 0 on the floor, negative above
    it) read on PX4's console, or None when PX4 does not answer with it."""
    with contextlib.suppress(subprocess.TimeoutExpired, OSError):
        rc, text = px4.command("listener", SIH_TRUTH_TOPIC, "-n", "1", timeout_s=5.0)
        fields = {k: float(v) for k, v in _TRUTH_FIELD.findall(text)}
        if rc == 0 and len(fields) == len(_TRUTH_KEYS):
            return fields
    return None


def record_sih_truth(every_s: float = 0.25) -> Callable[[FlightHandle], None]:
    """A ``fly(during=...)`` hook: SIH's ground truth every ``every_s`` while the daemon
    runs, to ``sih_truth.csv`` (``wall_s`` on the clock of the daemon's log lines)."""
    def hook(h: FlightHandle) -> None:
        with open(h.out / "sih_truth.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["wall_s", "x_m", "y_m", "z_m", "vx_m_s", "vy_m_s", "vz_m_s"])
            while h.daemon.poll() is None:
                t = time.time()
                s = sih_truth(h.px4)
                if s is not None:
                    w.writerow([f"{t:.3f}"] + [f"{s[k]:.4f}" for k in _TRUTH_KEYS])
                    f.flush()
                time.sleep(max(0.0, every_s - (time.time() - t)))
    return hook


def truth_during_mission(out: Path, daemon_lines: list[str]) -> dict[str, float]:
    """SIH's true height above its floor (m) from ``sih_truth.csv`` between the daemon's
    "mission started" and "mission ended" lines: n, min, max (n 0 without either)."""
    t0 = first_time(daemon_lines, "mission started")
    t1 = first_time(daemon_lines, "mission ended")
    heights = []
    if t0 is not None and t1 is not None and (out / "sih_truth.csv").is_file():
        with open(out / "sih_truth.csv", newline="") as f:
            heights = [-float(r["z_m"]) for r in csv.DictReader(f)
                       if t0 <= float(r["wall_s"]) <= t1]
    if not heights:
        return {"n": 0}
    return {"n": len(heights), "min_height_m": min(heights), "max_height_m": max(heights)}


def free_air_force(trajectory_csv: Path, *,
                   states: tuple[str, ...] = (State.EXPLORATION.name,)) -> dict[str, float]:
    """|filtered force estimate| (N) over the rows in ``states``: n, p50, p99, max; and how
    many rows were in a contact state."""
    mags, contact_rows = [], 0
    with open(trajectory_csv, newline="") as f:
        for row in csv.DictReader(f):
            name = row["state_name"]
            if name in CONTACT_STATES:
                contact_rows += 1
            if name in states:
                fx, fy = float(row["f_filt_x_body_n"]), float(row["f_filt_y_body_n"])
                if math.isfinite(fx) and math.isfinite(fy):
                    mags.append(math.hypot(fx, fy))
    a = np.asarray(mags)
    if a.size == 0:
        return {"n": 0, "contact_rows": contact_rows}
    return {"n": int(a.size), "p50_n": float(np.percentile(a, 50)),
            "p99_n": float(np.percentile(a, 99)), "max_n": float(a.max()),
            "contact_rows": contact_rows}


def run_px4_demo(world: str, out: Path, *, build: str | None = None,
                 max_time_s: float | None = None, user_config: dict[str, Any] | None = None,
                 quiet: bool = False, stop: threading.Event | None = None,
                 position: str = "vision") -> dict[str, Any]:
    """``snamd demo --autopilot px4``: the world flown by real PX4 over our HIL physics;
    ground-truth metrics into metrics.json (the daemon's own under "daemon"), map.png.
    RuntimeError (one line) without a PX4 build or when the daemon failed."""
    from snamd.config import VehicleConfig
    from snamd.map_writer import read_ply_points
    from snamd.mission_log import write_metrics, write_plot
    from snamd.occupancy import free_radius_m
    from snamd.types import EndReason

    from ..demo import _read_trajectory
    from ..metrics import compute_mission_metrics
    from .launcher import find_build, why_no_build

    px4_build = find_build(build)
    if px4_build is None:
        raise RuntimeError(why_no_build(build))
    t0 = time.monotonic()
    r = fly(px4_build, out, backend="hil", world=world, max_time_s=max_time_s or 600.0,
            timeout_s=(max_time_s or 600.0) + 240.0, user_config=user_config, quiet=quiet,
            stop=stop, position=position)
    try:
        dm = json.loads((r.out / "metrics.json").read_text())
    except (OSError, ValueError) as e:
        raise RuntimeError(f"the daemon left no readable metrics.json (exit {r.rc}: {e})"
                           ) from None
    w = load_world(world)
    # PX4's local origin is where the vehicle started: the daemon's frame is the world's
    # shifted by the start (sim_bridge.px4.mujoco_body puts PX4's origin there)
    start = np.array([*w.start_xy_m, 0.0])
    pts = np.asarray(read_ply_points(r.out / "map.ply"), float).reshape(-1, 3) + start
    end = dm.get("end_reason")
    traj = _read_trajectory(r.out / "trajectory.csv")
    traj.xy = [(x + start[0], y + start[1]) for x, y in traj.xy]
    metrics = compute_mission_metrics(
        w, pts, flight_time_s=float(dm.get("flight_time_s") or 0.0),
        map_bytes=(r.out / "map.ply").stat().st_size, loop_closed=bool(dm.get("loop_closed")),
        end_reason=EndReason(end) if end else None, profile=dm.get("profile"),
        world_name=w.name, traj_xy_m=traj.xy, free_radius_m=free_radius_m(VehicleConfig()),
        extra={"source": "demo", "autopilot": "px4", "px4_build": str(px4_build),
               "px4_position": position,
               "hil_speed": (r.hil_sim_s / r.hil_wall_s if r.hil_sim_s and r.hil_wall_s
                             else None),
               "px4_ready_s": r.px4_ready_s, "wall_time_s": time.monotonic() - t0,
               "daemon": {k: v for k, v in dm.items() if k != "config"},
               "config": dm.get("config")})
    write_metrics(r.out / "metrics.json", metrics)
    write_plot(r.out / "map.png", traj, pts, w,
               f"demo {w.name} - PX4 SITL (HIL) - {end or ''}")
    return metrics


def cmd_demo_px4(args, out: Path, stop) -> int:
    """``snamd demo --autopilot px4`` (sim_bridge/commands.py hands over): exit code."""
    from snamd.cli import fail
    from snamd.config import read_config_mapping

    from ..metrics import format_summary_table

    if args.speed != 1.0:
        return fail("--speed: PX4 over HIL runs in real time (1x only)")
    user = read_config_mapping(args.config) if args.config else {}
    if args.profile:
        user["profile"] = args.profile
    print(f"snamd demo: world {args.world}, PX4 SITL over HIL, position from "
          f"{args.px4_position} -> {out}/", flush=True)
    try:
        metrics = run_px4_demo(args.world, out, build=args.px4, max_time_s=args.max_time,
                               user_config=user, quiet=args.quiet, stop=stop.event,
                               position=args.px4_position)
    except (RuntimeError, OSError, ValueError) as e:
        return fail(f"demo failed: {e}", 1)
    print(format_summary_table(metrics))
    print(f"outputs in {out}/ (map.ply, map.png, trajectory.csv, metrics.json, px4.log)")
    return 0
