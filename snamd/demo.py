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

from .config import read_yaml


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def demo_daemon_config(user: dict[str, Any] | None, *, mav_port: int, arm_port: int,
                       speed: float, profile: str | None, max_time_s: float | None
                       ) -> dict[str, Any]:
    """The daemon's config for a demo: the user's file (if any) with the sim's link."""
    data = dict(user or {})
    if profile:
        data["profile"] = profile
    d = dict(data.get("daemon") or {})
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
                                 "arm neutral" in line or "taking off" in line):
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


def run_demo(world_arg: str, out: Path, *, speed: float = 1.0, profile: str | None = None,
             config: str | None = None, seed: int = 0, max_time_s: float | None = None,
             quiet: bool = False, sim_config: str | None = None,
             extra_autopilot_args: list[str] | None = None,
             env: dict[str, str] | None = None) -> dict[str, Any]:
    """Fly one demo mission; returns the final metrics (raises RuntimeError on failure)."""
    from sim_bridge.metrics import compute_mission_metrics
    from sim_bridge.worlds import load_world

    from .map_writer import read_ply_points
    from .mission_log import write_metrics, write_plot

    world = load_world(world_arg)
    user = read_yaml(config) if config else None
    if user is not None and not isinstance(user, dict):
        raise ValueError(f"{config}: expected a mapping at the top level")
    out.mkdir(parents=True, exist_ok=True)
    simdir = out / "sim"
    simdir.mkdir(exist_ok=True)
    mav_port, arm_port = free_udp_port(), free_udp_port()
    dcfg = demo_daemon_config(user, mav_port=mav_port, arm_port=arm_port, speed=speed,
                              profile=profile, max_time_s=max_time_s)
    cfg_path = out / "daemon.yaml"
    cfg_path.write_text(yaml.safe_dump(dcfg, sort_keys=False))
    child_env = dict(os.environ, PYTHONUNBUFFERED="1", **(env or {}))

    ap_cmd = [sys.executable, "-m", "sim_bridge.mavlink_autopilot", "--world", world_arg,
              "--speed", f"{speed:g}", "--target", f"udp:127.0.0.1:{mav_port}",
              "--arm-feed", f"127.0.0.1:{arm_port}", "--truth-out", str(simdir),
              "--seed", str(seed)]
    if config:
        ap_cmd += ["--config", str(config)]
    if profile:
        ap_cmd += ["--profile", profile]
    if sim_config:
        ap_cmd += ["--sim-config", str(sim_config)]
    ap_cmd += list(extra_autopilot_args or [])
    d_cmd = [sys.executable, "-m", "snamd.cli", "run", "--config", str(cfg_path),
             "--mission-dir", str(out)]
    ap_log = (simdir / "autopilot.log").open("wb")
    ap = subprocess.Popen(ap_cmd, stdout=ap_log, stderr=subprocess.STDOUT, env=child_env)
    dm = subprocess.Popen(d_cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                          env=child_env)
    lines: list[str] = []
    relay = threading.Thread(target=_relay, args=(dm.stdout, None if quiet else sys.stdout,
                                                  "  ", lines), daemon=True)
    relay.start()
    mission_s = (max_time_s if max_time_s is not None else 600.0)
    timeout_s = mission_s / speed + 120.0
    wall0 = time.monotonic()
    try:
        rc = dm.wait(timeout=timeout_s)
    except (subprocess.TimeoutExpired, KeyboardInterrupt) as e:
        dm.send_signal(signal.SIGTERM)
        with contextlib.suppress(subprocess.TimeoutExpired):
            dm.wait(timeout=20)
        if dm.poll() is None:
            dm.kill()
        if isinstance(e, KeyboardInterrupt):
            raise
        rc = -1
    finally:
        if ap.poll() is None:
            ap.send_signal(signal.SIGTERM)
            try:
                ap.wait(timeout=10)
            except subprocess.TimeoutExpired:
                ap.kill()
                ap.wait()
        ap_log.close()
        relay.join(timeout=5)
    wall = time.monotonic() - wall0
    (out / "daemon-output.txt").write_text("\n".join(lines) + "\n")
    if rc != 0:
        tail = "\n".join(lines[-15:])
        raise RuntimeError(f"the daemon exited with code {rc}; its last lines:\n{tail}")
    dm_metrics_path = out / "metrics.json"
    try:
        dm_metrics = json.loads(dm_metrics_path.read_text())
    except (OSError, ValueError) as e:
        raise RuntimeError(f"the daemon left no readable metrics.json ({e})") from None
    truth: dict[str, Any] = {}
    with contextlib.suppress(OSError, ValueError):
        truth = json.loads((simdir / "truth.json").read_text())
    pts = read_ply_points(out / "map.ply")
    first_touch = truth.get("first_contact_s")
    first_trav = dm_metrics.get("first_traversal_s")
    latency = first_trav - first_touch if first_touch is not None and first_trav is not None \
        else None
    from .types import EndReason
    end = dm_metrics.get("end_reason")
    end_reason = EndReason(end) if end else None
    metrics = compute_mission_metrics(
        world, pts, flight_time_s=float(dm_metrics.get("flight_time_s") or 0.0),
        map_bytes=(out / "map.ply").stat().st_size, contact_latency_s=latency,
        loop_closed=bool(dm_metrics.get("loop_closed")), end_reason=end_reason,
        profile=dm_metrics.get("profile"), seed=seed, world_name=world.name,
        extra={"source": "demo", "speed": speed, "wall_time_s": wall,
               "first_true_touch_s": first_touch, "first_traversal_s": first_trav,
               "daemon": {k: v for k, v in dm_metrics.items() if k != "config"},
               "sim": truth, "config": dm_metrics.get("config")})
    write_metrics(dm_metrics_path, metrics)
    traj = _read_trajectory(out / "trajectory.csv")
    title = f"demo {world.name} - profile {metrics.get('profile')} - {end or ''}"
    write_plot(out / "map.png", traj, np.asarray(pts).reshape(-1, 3), world, title)
    return metrics


def default_out(world_arg: str) -> Path:
    stem = Path(world_arg).stem if world_arg.endswith((".yaml", ".yml")) else world_arg
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path("out") / f"demo-{stem}-{stamp}"
