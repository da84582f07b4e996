"""The plant: XPLORER's physics, its flight controller and its sensors as one part.

Every simulator steps the vehicle through :class:`Plant` (RotorPy's ``vehicle.step(state,
control, dt)`` shape: one method, plain data out): the lock-step mission
(:mod:`sim_bridge.mission`) and the MAVLink sim autopilot
(:mod:`sim_bridge.autopilot_px4like`). One :meth:`Plant.step` is one physics step
(``dt_s``, 2 ms):

1. the true state ``s`` before the step is read (:meth:`XplorerSim.state`);
2. the controller turns it into the actuation, a horizontal force at the CG and a yaw
   torque (``controller.update(t_s, s)``, held between its own runs);
3. the sensors sample ``s`` when their clocks say so: odometry with the attitude that
   actuation implies on the planar model (:func:`sim_bridge.autopilot.attitude_quaternion`,
   thrust ``(Fx, Fy, m g)``), the arm angles;
4. the physics steps with the actuation.

The controller is a separable piece: anything with ``update(t_s, state) -> (force_world_n,
torque_z_nm)``; the emulated PX4 controller (:class:`sim_bridge.autopilot.EmulatedAutopilot`)
is one, a later simulator puts what its own controller commands there instead.

``grounded``: the vehicle stands on the ground (the MAVLink autopilot's height model says
so): no actuation, the controller is not run, and the planar velocities are zeroed after
the step, so it stays where it landed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from snamd.types import ArmAngles, Odometry

from .autopilot import EmulatedAutopilot, attitude_quaternion
from .physics import TrueState, XplorerSim
from .sensors import Sensors
from .sim_config import SimConfig


class Controller(Protocol):
    """The flight controller a plant is flown by."""

    def update(self, t_s: float, state: TrueState) -> tuple[np.ndarray, float]:
        """(force_world_n (2,), torque_z_nm) to apply from ``t_s`` on."""
        ...


@dataclass(frozen=True)
class PlantStep:
    """What one physics step saw and produced.

    ``state``: the true state the step started from (the one the controller and the
    sensors saw). ``q_wb``: the true attitude (w, x, y, z; FLU -> ENU) implied by the
    actuation, computed only when the odometry stream had a sample to take or to publish
    (else None). ``odometry`` /
    ``arm_angles``: the sensors' new samples, None when none was due or it was dropped."""

    state: TrueState
    force_world_n: np.ndarray
    torque_z_nm: float
    q_wb: tuple[float, float, float, float] | None
    odometry: Odometry | None
    arm_angles: ArmAngles | None


class Plant:
    """Physics + controller + sensors, stepped as one part."""

    def __init__(self, physics: XplorerSim, controller: Controller, sensors: Sensors, *,
                 mass_kg: float, gravity_m_s2: float):
        self.physics = physics
        self.controller = controller
        self.sensors = sensors
        self.mass_kg = float(mass_kg)
        self.gravity_m_s2 = float(gravity_m_s2)
        self.dt_s = physics.dt_s

    @classmethod
    def emulated_px4(cls, world, vehicle, sim_cfg: SimConfig, seed: int | None,
                     gravity_m_s2: float) -> Plant:
        """XPLORER in ``world`` flown by the emulated PX4 controller, holding its start
        pose, with the sensors seeded by ``seed``."""
        physics = XplorerSim(world, vehicle, sim_cfg.physics)
        controller = EmulatedAutopilot(sim_cfg.autopilot, vehicle.mass_kg,
                                       vehicle.yaw_inertia_kg_m2)
        st = physics.state()
        controller.set_setpoint(st.pos_xy_m, st.yaw_rad)
        sensors = Sensors(sim_cfg.sensors, vehicle, seed, height_m=sim_cfg.physics.body_z_m,
                          gravity_m_s2=gravity_m_s2)
        return cls(physics, controller, sensors, mass_kg=vehicle.mass_kg,
                   gravity_m_s2=gravity_m_s2)

    @property
    def t_s(self) -> float:
        return self.physics.t_s

    def state(self) -> TrueState:
        """The true state now (between steps)."""
        return self.physics.state()

    def step(self, grounded: bool = False) -> PlantStep:
        """Advance one physics step (see the module docstring)."""
        s = self.physics.state()
        t = s.t_s
        if grounded:
            force, torque = np.zeros(2), 0.0
        else:
            force, torque = self.controller.update(t, s)
        q = odom = None
        if self.sensors.odometry_due(t):
            q = attitude_quaternion(force, s.yaw_rad, self.mass_kg, self.gravity_m_s2)
            odom = self.sensors.odometry(t, s, q)
        arms = self.sensors.arm_angles(t, s)
        self.physics.step(force, torque)
        if grounded:
            self.physics.data.qvel[0:3] = 0.0
        return PlantStep(s, force, torque, q, odom, arms)
