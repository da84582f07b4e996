"""``snamd demo``: a whole simulated mission over real MAVLink, as on the drone.

Two processes on UDP loopback, as on the vehicle: the simulated autopilot
(``python -m sim_bridge.mavlink_autopilot``: PX4-like MAVLink endpoint, MuJoCo physics,
the arm-angle feed) and the daemon (``snamd run`` in sim mode: arms, takes off, calibrates
the arms in a hover, enters OFFBOARD, flies the SNAM mission). When the daemon has ended
the mission the autopilot is stopped and, because this is a simulation, the ground-truth
metrics are computed from the world file exactly as ``snamd sim`` computes them (the
daemon itself only writes what a real flight can know).

The folder it prints holds map.ply, map.png, trajectory.csv, metrics.json, the
recording and the daemon's log; ``sim/`` holds the autopilot's log and ground truth.

SIGTERM and SIGINT (``docker stop``, Ctrl-C) stop it as they stop the daemon on the drone:
the signal is passed to the daemon (Hold, its files), then the autopilot is stopped and the
metrics and map.png are made as after any end; exit 0. The children run in process groups of
their own, so a terminal's Ctrl-C reaches this process only and the order holds. On Linux
each child also gets SIGTERM when this process dies, however it dies (SIGKILL, OOM): a
group of its own would otherwise leave the autopilot flying on, orphaned, for ever.
"""

from __future__ import annotations

import contextlib
import csv
import datetime as _dt
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import yaml

from snamd.config import read_config_mapping
from snamd.config_schema import MissionConfig
from snamd.daemon_config import load_daemon_config
from snamd.map_writer import read_ply_points
from snamd.mission_log import preload_plot, write_metrics, write_plot
from snamd.occupancy import free_radius_m
from snamd.stop_signals import StopSignals
from snamd.types import EndReason

from .child_process import term_with_parent
from .explore_setup import MARGIN_M as EXPLORE_MARGIN_M
from .explore_setup import MAX_TIME_S as EXPLORE_MAX_TIME_S
from .explore_setup import world_extent_m
from .metrics import compute_mission_metrics
from .worlds import World, load_world

DEMO_ODOM_TIMEOUT_S = 0.5
DEMO_LOOP_STALL_S = 0.35
EXPLORE_FENCE_MARGIN_M = 0.5


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def demo_daemon_config(user: dict[str, Any] | None, *, mav_port: int, arm_port: int,
                       speed: float, profile: str | None, max_time_s: float | None,
                       explore_world: World | None = None) -> dict[str, Any]:
    """The daemon's config for a demo: the user's file (if any) with the sim's link.

    ``explore_world``: the explore mission in that world; the bounds the user's file does
    not set are the world's extent (sim_bridge.explore_setup), and a geofence it does not set
    is those bounds plus ``EXPLORE_FENCE_MARGIN_M`` (the daemon's default +-5 m would cut a
    larger room short)."""
    data = dict(user or {})
    if explore_world is not None:
        m = dict(data.get("mission") or {})
        m["kind"] = "explore"
        ex = dict(m.get("explore") or {})
        if "bounds_min_enu_m" not in ex and "bounds_max_enu_m" not in ex:
            lo, hi = world_extent_m(explore_world)
            ex["bounds_min_enu_m"] = [float(v) for v in lo - EXPLORE_MARGIN_M]
            ex["bounds_max_enu_m"] = [float(v) for v in hi + EXPLORE_MARGIN_M]
        m["explore"] = ex
        m.setdefault("max_time_s", EXPLORE_MAX_TIME_S)
        data["mission"] = m
        dd = dict(data.get("daemon") or {})
        if "geofence_min_enu_m" not in dd and "geofence_max_enu_m" not in dd:
            lo = [v - EXPLORE_FENCE_MARGIN_M for v in ex["bounds_min_enu_m"]]
            hi = [v + EXPLORE_FENCE_MARGIN_M for v in ex["bounds_max_enu_m"]]
            dd["geofence_min_enu_m"] = [*lo, 0.2]
            dd["geofence_max_enu_m"] = [*hi, 2.0]
        data["daemon"] = dd
    if profile:
        data["profile"] = profile
    d = dict(data.get("daemon") or {})
    # a demo shares a desktop machine (or a CI runner) with everything else: it tolerates
    # scheduling stalls the drone's 0.2 s limits would turn into a Hold (configs/drone.yaml
    # and the fault tests keep 0.2 s)
    d.setdefault("odom_timeout_s", DEMO_ODOM_TIMEOUT_S)
    d.setdefault("loop_stall_s", DEMO_LOOP_STALL_S)
    d.update({"mode": "sim", "connection": f"udpin://127.0.0.1:{mav_port}",
              "time_scale": float(speed)})
    data["daemon"] = d
    a = dict(data.get("arms") or {})
    a.update({"source": "udp", "udp_host": "127.0.0.1", "udp_port": arm_port})
    data["arms"] = a
    if max_time_s is not None:
        m = dict(data.get("mission") or {})
        m["max_time_s"] = float(max_time_s)
        data["mission"] = m
    return data


def _relay(stream, sink, prefix: str, keep: list[str]) -> None:
    """Forward a child's lines to the terminal (progress and warnings) and keep them all."""
    for raw in iter(stream.readline, b""):
        line = raw.decode(errors="replace").rstrip()
        keep.append(line)
        if sink is not None and (" progress " in line or "WARNING" in line or
                                 "ERROR" in line or "mission" in line or
                                 "arm neutral" in line or "taking off" in line or
                                 "live view" in line):
            msg = line.split(": ", 1)[-1] if " snamd." in line else line
            print(f"{prefix}{msg}", file=sink, flush=True)


def _read_trajectory(path: Path) -> SimpleNamespace:
    t, xy, st = [], [], []
    with contextlib.suppress(OSError), path.open() as f:
        for row in csv.DictReader(f):
            try:
                t.append(float(row["t_s"]))
                xy.append((float(row["x_m"]), float(row["y_m"])))
                st.append(int(row["state"]))
            except (KeyError, ValueError):
                continue
    return SimpleNamespace(t=t, xy=xy, state=st)


class DemoRun:
    """The two processes of a demo mission; tests drive faults through :meth:`control`."""

    def __init__(self, world_arg: str, out: Path, *, speed: float = 1.0,
                 profile: str | None = None, config: str | None = None, seed: int = 0,
                 max_time_s: float | None = None, quiet: bool = False,
                 sim_config: str | None = None, daemon_overrides: dict | None = None,
                 env: dict[str, str] | None = None, mission: str | None = None,
                 live_port: int | None = None):
        self.world_arg = world_arg
        self.world = load_world(world_arg)
        self.out = Path(out)
        self.speed = speed
        self.seed = seed
        self.max_time_s = max_time_s
        self.quiet = quiet
        user = read_config_mapping(config) if config else None
        self.out.mkdir(parents=True, exist_ok=True)
        self.simdir = self.out / "sim"
        self.simdir.mkdir(exist_ok=True)
        mav_port, arm_port = free_udp_port(), free_udp_port()
        self.control_addr = ("127.0.0.1", free_udp_port())
        dcfg = demo_daemon_config(user, mav_port=mav_port, arm_port=arm_port, speed=speed,
                                  profile=profile, max_time_s=max_time_s,
                                  explore_world=self.world if mission == "explore" else None)
        if daemon_overrides:
            dcfg["daemon"].update(daemon_overrides)
        if live_port is not None:   # snamd demo --live: the daemon's Foxglove view
            dcfg["live"] = {**(dcfg.get("live") or {}), "enabled": True, "port": live_port}
        self.mission_time_s = float((dcfg.get("mission") or {}).get(
            "max_time_s", MissionConfig().max_time_s))
        self.cfg_path = self.out / "daemon.yaml"
        self.cfg_path.write_text(yaml.safe_dump(dcfg, sort_keys=False))
        self.env = dict(os.environ, PYTHONUNBUFFERED="1", **(env or {}))
        self.ap_cmd = [sys.executable, "-m", "sim_bridge.mavlink_autopilot",
                       "--world", world_arg, "--speed", f"{speed:g}",
                       "--target", f"udp:127.0.0.1:{mav_port}",
                       "--bind", f"127.0.0.1:{free_udp_port()}",
                       "--arm-feed", f"127.0.0.1:{arm_port}",
                       "--control", f"{self.control_addr[0]}:{self.control_addr[1]}",
                       "--truth-out", str(self.simdir), "--seed", str(seed)]
        if config:
            self.ap_cmd += ["--config", str(config)]
        if profile:
            self.ap_cmd += ["--profile", profile]
        if sim_config:
            self.ap_cmd += ["--sim-config", str(sim_config)]
        self.d_cmd = [sys.executable, "-m", "snamd.cli", "run", "--config", str(self.cfg_path),
                      "--mission-dir", str(self.out)]
        self.lines: list[str] = []
        self.ap: subprocess.Popen | None = None
        self.dm: subprocess.Popen | None = None

    def start(self) -> None:
        preload_plot()      # map.png is drawn here at the end: matplotlib ready by then
        self._ap_log = (self.simdir / "autopilot.log").open("wb")
        # each child in a process group of its own: a Ctrl-C at the terminal reaches only
        # this process, which stops the daemon first (Hold, files) and the autopilot after;
        # had the autopilot got the SIGINT too, the daemon's Hold would go unanswered
        self.ap = subprocess.Popen(self.ap_cmd, stdout=self._ap_log, stderr=subprocess.STDOUT,
                                   env=self.env, process_group=0,
                                   preexec_fn=term_with_parent)
        self.dm = subprocess.Popen(self.d_cmd, stdout=subprocess.PIPE,
                                   stderr=subprocess.STDOUT, env=self.env, process_group=0,
                                   preexec_fn=term_with_parent)
        self._relay = threading.Thread(
            target=_relay, args=(self.dm.stdout, None if self.quiet else sys.stdout, "  ",
                                 self.lines), daemon=True)
        self._relay.start()
        self.wall0 = time.monotonic()

    def control(self, command: str, timeout_s: float = 2.0) -> str:
        """One command on the sim autopilot's fault-injection channel; its reply."""
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.settimeout(timeout_s)
            s.sendto(command.encode(), self.control_addr)
            return s.recv(65536).decode(errors="replace")

    def wait(self, timeout_s: float | None = None, stop: StopSignals | None = None) -> int:
        """Wait for the daemon to end its mission; then stop the autopilot.

        ``stop``: this process's SIGTERM/SIGINT flag; its first signal is passed on to the
        daemon, which ends the mission as on the drone (Hold, files, exit 0)."""
        assert self.dm is not None and self.ap is not None
        if timeout_s is None:
            timeout_s = self.mission_time_s / self.speed + 120.0
        t_end = time.monotonic() + timeout_s
        forwarded = False
        self.ap_exit: int | None = None
        try:
            while True:
                if stop is not None and stop.signame is not None and not forwarded:
                    forwarded = True
                    self.dm.send_signal(signal.Signals[stop.signame])
                if self.ap.poll() is not None and self.ap_exit is None:
                    # the autopilot gave up (a bad file, a crash): the daemon would wait
                    # for it for ever; stop it as a signal would and say why
                    self.ap_exit = self.ap.returncode
                    self.dm.send_signal(signal.SIGTERM)
                try:
                    rc = self.dm.wait(timeout=min(0.1, max(0.0, t_end - time.monotonic())))
                    break
                except subprocess.TimeoutExpired:
                    if time.monotonic() >= t_end:
                        raise
        except (subprocess.TimeoutExpired, KeyboardInterrupt) as e:
            self.dm.send_signal(signal.SIGTERM)
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.dm.wait(timeout=20)
            if self.dm.poll() is None:
                self.dm.kill()
            self.stop_autopilot()
            if isinstance(e, KeyboardInterrupt):
                raise
            rc = -1
        self.stop_autopilot()
        self.wall_s = time.monotonic() - self.wall0
        (self.out / "daemon-output.txt").write_text("\n".join(self.lines) + "\n")
        return rc

    def stop_autopilot(self) -> None:
        if self.ap is not None and self.ap.poll() is None:
            self.ap.send_signal(signal.SIGTERM)
            try:
                self.ap.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.ap.kill()
                self.ap.wait()
        if getattr(self, "_ap_log", None) is not None:
            self._ap_log.close()
        if getattr(self, "_relay", None) is not None:
            self._relay.join(timeout=5)

    def finish(self) -> dict[str, Any]:
        """Ground-truth metrics (as ``snamd sim`` computes them) and map.png."""
        out = self.out
        try:
            dm_metrics = json.loads((out / "metrics.json").read_text())
        except (OSError, ValueError) as e:
            raise RuntimeError(f"the daemon left no readable metrics.json ({e})") from None
        truth: dict[str, Any] = {}
        with contextlib.suppress(OSError, ValueError):
            truth = json.loads((self.simdir / "truth.json").read_text())
        pts = read_ply_points(out / "map.ply")
        first_touch = truth.get("first_contact_s")
        first_trav = dm_metrics.get("first_traversal_s")
        latency = first_trav - first_touch \
            if first_touch is not None and first_trav is not None else None
        end = dm_metrics.get("end_reason")
        traj = _read_trajectory(out / "trajectory.csv")
        vehicle = load_daemon_config(self.cfg_path).snam.vehicle
        metrics = compute_mission_metrics(
            self.world, pts, flight_time_s=float(dm_metrics.get("flight_time_s") or 0.0),
            map_bytes=(out / "map.ply").stat().st_size, contact_latency_s=latency,
            loop_closed=bool(dm_metrics.get("loop_closed")),
            end_reason=EndReason(end) if end else None, profile=dm_metrics.get("profile"),
            seed=self.seed, world_name=self.world.name,
            traj_xy_m=traj.xy, free_radius_m=free_radius_m(vehicle),
            extra={"source": "demo", "speed": self.speed,
                   "wall_time_s": getattr(self, "wall_s", None),
                   "first_true_touch_s": first_touch, "first_traversal_s": first_trav,
                   "daemon": {k: v for k, v in dm_metrics.items() if k != "config"},
                   "sim": truth, "config": dm_metrics.get("config")})
        write_metrics(out / "metrics.json", metrics)
        title = f"demo {self.world.name} - profile {metrics.get('profile')} - {end or ''}"
        write_plot(out / "map.png", traj, np.asarray(pts).reshape(-1, 3), self.world, title,
                   vehicle=vehicle)
        return metrics


def run_demo(world_arg: str, out: Path, *, stop: StopSignals | None = None,
             **kw) -> dict[str, Any] | None:
    """Fly one demo mission; the final metrics (RuntimeError when the daemon fails).

    ``stop`` (``snamd demo``'s SIGTERM/SIGINT): a signal ends the mission as the daemon
    ends it on the drone; the metrics and map.png are still made. None: the signal came
    before the mission started, so there is nothing to write."""
    run = DemoRun(world_arg, out, **kw)
    run.start()
    rc = run.wait(stop=stop)
    if rc == 0 and stop is not None and stop.signame is not None and \
            not any("mission started" in line for line in run.lines):
        return None
    if run.ap_exit is not None:
        log = (run.simdir / "autopilot.log").read_text(errors="replace").splitlines()
        tail = "\n".join(log[-5:])
        raise RuntimeError(f"the simulated autopilot exited with code {run.ap_exit} before "
                           f"the mission ended; its last lines:\n{tail}")
    if rc != 0:
        tail = "\n".join(run.lines[-15:])
        raise RuntimeError(f"the daemon exited with code {rc}; its last lines:\n{tail}")
    return run.finish()


def default_out(world_arg: str) -> Path:
    stem = Path(world_arg).stem if world_arg.endswith((".yaml", ".yml")) else world_arg
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path("out") / f"demo-{stem}-{stamp}"
