"""Real-time factor of the simulator: 60 s of sliding along the box world's face.

The emulated autopilot presses the vehicle's front guards against the box face with
about 1.25 N (a crude 50 Hz integral force loop on the true contact force stands in for
the core: the setpoint offset into the face grows by 0.5 m/(N s) * (1.25 N - F_n); with
PX4's gains a position error of 1 m only asks for 2 N) while the setpoint sweeps back
and forth along the face at 0.12 m/s.

1. closed loop: physics + autopilot + sensors, as the lock-step runner drives them;
2. physics alone: the recorded force/torque sequence replayed open loop (the run is
   deterministic, so it retraces the same trajectory - checked).

Usage: .venv/bin/python benchmarks/bench_physics.py [--seconds 60]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from sim_bridge.autopilot import EmulatedAutopilot, attitude_quaternion
from sim_bridge.physics import XplorerSim
from sim_bridge.sensors import Sensors
from sim_bridge.sim_config import SimConfig
from sim_bridge.worlds import load_world
from snamd.config import VehicleConfig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    args = ap.parse_args()

    vehicle = VehicleConfig()
    cfg = SimConfig()
    world = load_world("box")
    sim = XplorerSim(world, vehicle, cfg.physics)
    pilot = EmulatedAutopilot(cfg.autopilot, vehicle.mass_kg, vehicle.yaw_inertia_kg_m2)
    sensors = Sensors(cfg.sensors, vehicle, seed=1, height_m=cfg.physics.body_z_m)
    g = cfg.autopilot.gravity_m_s2
    n = int(round(args.seconds / sim.dt_s))
    speed, y_lim = 0.12, 0.35
    f_des, k_force = 1.25, 0.5
    x_sp = 1.0 - 0.215 + 0.02          # box face at x = 1.0, guards reach 0.215 m
    x_off = 0.0
    every = int(round(0.02 / sim.dt_s))

    # ---- closed loop
    forces = np.zeros((n, 2))
    torques = np.zeros(n)
    normal = []
    t0 = time.perf_counter()
    for k in range(n):
        st = sim.state()
        t = st.t_s
        phase = (t * speed) % (4 * y_lim)          # triangle wave in y
        y_sp = -y_lim + (phase if phase < 2 * y_lim else 4 * y_lim - phase)
        if t < 2.0:
            y_sp = -y_lim
        if k % every == 0 and t > 2.0:     # "core" at 50 Hz
            fn = -sim.total_contact_force_world_n()[0]
            x_off = max(0.0, min(1.0, x_off + k_force * (f_des - fn) * every * sim.dt_s))
            x_sp = float(st.pos_xy_m[0]) + x_off
        pilot.set_setpoint((x_sp, y_sp), 0.0)
        f, tq = pilot.update(t, st)
        if sensors.odometry_due(t):
            sensors.odometry(t, st, attitude_quaternion(f, st.yaw_rad, vehicle.mass_kg, g))
        sensors.arm_angles(t, st)
        sim.step(f, tq)
        forces[k] = f
        torques[k] = tq
        if t > 5.0:
            normal.append(-sim.total_contact_force_world_n()[0])
    wall_closed = time.perf_counter() - t0
    end_closed = sim.state()

    # ---- physics alone (replay)
    sim.reset()
    t0 = time.perf_counter()
    for k in range(n):
        sim.step(forces[k], torques[k])
    wall_phys = time.perf_counter() - t0
    end_phys = sim.state()
    same = (np.array_equal(end_closed.pos_xy_m, end_phys.pos_xy_m)
            and np.array_equal(end_closed.arm_bend_rad, end_phys.arm_bend_rad))

    sim_s = n * sim.dt_s
    in_contact = sum(1 for v in normal if v > 0.05) / max(1, len(normal))
    print(f"box slide, {sim_s:.0f} s simulated, dt {sim.dt_s * 1e3:.1f} ms "
          f"({n} steps), contact {100 * in_contact:.0f} % of the time, "
          f"normal force {statistics.fmean(normal):.2f} +- {statistics.pstdev(normal):.2f} N")
    print(f"physics alone:                 real-time factor {sim_s / wall_phys:7.1f}x "
          f"({1e6 * wall_phys / n:.1f} us/step)")
    print(f"physics + autopilot + sensors: real-time factor {sim_s / wall_closed:7.1f}x "
          f"({1e6 * wall_closed / n:.1f} us/step)")
    print(f"replay reproduces the closed-loop run exactly: {same}")


if __name__ == "__main__":
    main()
