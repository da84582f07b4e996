"""The one entry point every caller uses: ``Core.step(t_s, odometry, arm_angles)``.

Pure and deterministic: no clocks, files, sockets or threads; time is an argument, and the
same sequence of inputs gives the same outputs bit for bit (replay relies on it). Called
at the control rate (50 Hz) by the daemon, the lock-step simulator and replay alike.

Per tick: wrench estimate (snamd/wrench.py) -> body frame (eq 3.3) -> wrench filter
(eq 3.4 for the thesis profile) and yaw-rate low-pass (eq 3.6) -> state machine with its
controllers (snamd/fsm.py) -> mapper while mapping is active -> setpoint out.

Mapping is active while armed and the filtered force exceeds f_map, and stays active until
both force components fall below f_map_stop (the lab's hysteresis). Non-finite odometry
is a fault: the core holds the last setpoint, maps nothing and reports it once; when the
odometry is finite again it carries on.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .config_schema import SnamConfig
from .explore import ExploreMission
from .filters import make_wrench_filter, make_yaw_rate_filter
from .frames import rot_body_to_world, wrap_2pi, yaw_from_quat
from .fsm import AXES, IN_CONTACT_STATES, FsmInput, SnamFsm
from .mapping import make_mapper
from .types import (
    ArmAngles,
    EndReason,
    EventKind,
    MissionEvent,
    Odometry,
    Setpoint,
    State,
    StepOutput,
    WrenchEstimate,
)
from .vehicle import VehicleGeometry

_EMPTY = np.zeros((0, 3))

class Core:
    def __init__(self, cfg: SnamConfig):
        from .wrench import WrenchEstimator  # local: keeps import order obvious

        if cfg.mission.kind == "explore":   # its circles' normal (mission.explore.normal_mode)
            cfg = dataclasses.replace(cfg, control=dataclasses.replace(
                cfg.control, normal_mode=cfg.mission.explore.normal_mode))
        self.cfg = cfg
        self.geom = VehicleGeometry(cfg.vehicle)
        self.estimator = WrenchEstimator(cfg.vehicle, cfg.wrench)
        self.wrench_filter = make_wrench_filter(cfg.filters)
        self.yaw_rate_filter = make_yaw_rate_filter(cfg.filters)
        # explore: a mission above the tactile state machine, stepped the same way
        self.explore = ExploreMission(cfg) if cfg.mission.kind == "explore" else None
        self.fsm: SnamFsm | ExploreMission = self.explore or SnamFsm(cfg)
        self.mapper = self._new_mapper()
        self.t_last: float | None = None
        self.z_hold: float | None = None
        self.mapping_on = False
        self.fault_active = False
        self.last_setpoint: Setpoint | None = None
        self.points_total = 0
        self._flushed = False
        self._zero_wrench = WrenchEstimate((0.0, 0.0), (0.0, 0.0), (0.0, 0.0, 0.0, 0.0),
                                           (0.0, 0.0), self.estimator.source_label, 0)
        self.last_wrench = self._zero_wrench

    def _new_mapper(self):
        """The configured mapper (continuous normal: the contact mapper follows faces)."""
        return make_mapper(self.geom, self.cfg.mapping,
                           along_face=self.cfg.control.normal_mode == "continuous")

    @property
    def state(self) -> State:
        return self.fsm.state

    def flush_map(self) -> np.ndarray:
        """Release the points the mapper still holds (end of mission); once."""
        if self._flushed:
            return _EMPTY
        self._flushed = True
        pts = self.mapper.flush()
        self.points_total += len(pts)
        return pts

    def stop(self, t_s: float, reason: EndReason = EndReason.STOPPED) -> list[MissionEvent]:
        """End the mission from outside (pilot, signal, end of recording): hold."""
        return self.fsm.stop(t_s, reason)

    def step(self, t_s: float, odom: Odometry, arms: ArmAngles | None = None,
             armed: bool = True) -> StepOutput:
        events: list[MissionEvent] = []
        if not odom.is_finite():
            if not self.fault_active:
                events.append(MissionEvent(EventKind.ODOMETRY_FAULT, "fault: non-finite "
                                           "odometry, holding the last setpoint"))
            self.fault_active = True
            return StepOutput(self.last_setpoint, self.fsm.state, _EMPTY, self.last_wrench,
                              events, self.fsm.end_reason)
        if self.fault_active:
            events.append(MissionEvent(EventKind.ODOMETRY_BACK, "odometry finite again, resuming"))
            self.fault_active = False
        dt = 1.0 / self.cfg.control.control_rate_hz if self.t_last is None \
            else min(max(t_s - self.t_last, 1e-4), 0.5)
        self.t_last = t_s
        pos = np.asarray(odom.pos_enu_m, float)
        if self.z_hold is None:
            self.z_hold = float(pos[2])
        yaw = yaw_from_quat(odom.q_wb)
        rot = rot_body_to_world(yaw)

        conformed = self.fsm.conformed
        f_world, cov_w, arm_f = self.estimator.update(t_s, odom, arms, conformed)
        f_body = rot.T @ f_world
        cov_b = rot.T @ cov_w @ rot
        f_filt = np.asarray(self.wrench_filter.update(f_body), float)
        yaw_rate_f = float(np.asarray(self.yaw_rate_filter.update(odom.yaw_rate_rad_s)).ravel()[0])

        guards = arm_f.in_contact if arm_f is not None and arm_f.n_ok == self.geom.n_arms \
            else None
        ringing = arm_f is not None and arm_f.ringing
        out = self.fsm.step(FsmInput(t_s, dt, pos[:2], yaw, yaw_rate_f, f_filt, guards,
                                     None if arm_f is None else arm_f.bend_rad,
                                     None if guards is None else arm_f.guard_normal_body,
                                     ringing,
                                     None if guards is None else arm_f.guard_f_body_n))
        events += out.events      # typed by the state machine itself (MissionEvent)

        # mapping hysteresis (lab code: on above f_map, off when both components < f_map_stop)
        th = self.cfg.thresholds
        f_mag = float(np.linalg.norm(f_filt))
        was = self.mapping_on
        # (only in contact: in Exploration the push of accelerating to the explore speed
        # alone reads 0.2-0.6 N, and the hysteresis flickered "mapping on" and "off" in the
        # log with nothing to map; the contact that follows is above f_0 > f_map anyway)
        if not armed or out.state not in IN_CONTACT_STATES:
            self.mapping_on = False
        elif f_mag > th.f_map_n:
            self.mapping_on = True
        elif np.all(np.abs(f_filt) < th.f_map_stop_n):
            self.mapping_on = False
        if self.mapping_on != was:
            events.append(MissionEvent(EventKind.MAPPING,
                                       "mapping on" if self.mapping_on else "mapping off"))

        new_pts = _EMPTY
        # the contact mapper maps the faces in Traversal: while pivoting on a corner the
        # touching rim point is the corner itself, already mapped as the face's last point
        # (and the axis-aligned normal of the arm model does not hold while the guard rolls)
        map_states = IN_CONTACT_STATES \
            if self.cfg.mapping.mapper == "block" else (State.TACTILE_TRAVERSAL,)
        # (nor from arms swinging after a yaw snap: PX4 over HIL put 12 points 0.2-0.5 m
        # out in free air past a block's end)
        if self.mapping_on and out.state in map_states and not ringing:
            cn = out.contact_normal_body
            pcn = AXES[out.prev_contact_normal] if out.prev_contact_normal else None
            guard_f = arm_f.guard_f_body_n if arm_f is not None and arm_f.n_ok > 0 else None
            bends = arm_f.bend_rad if arm_f is not None else None
            new_pts = self.mapper.update(
                pos_enu_m=pos, yaw_rad=yaw, f_body_n=f_filt, guard_f_body_n=guard_f,
                bend_rad=bends, contact_normal_body=cn, corner=out.corner,
                prev_contact_normal_body=pcn,
                move_dir_body=out.move_dir_body,
                face_id=out.face_id,
                guard_normal_body=arm_f.guard_normal_body if guard_f is not None else None)
            self.points_total += len(new_pts)
        if out.mapper_reset:      # explore: an obstacle done; the next one maps afresh
            done = self.mapper.flush()
            self.points_total += len(done)
            new_pts = np.vstack([new_pts, done])
            self.mapper = self._new_mapper()
        if out.state == State.DONE and not self._flushed:
            new_pts = np.vstack([new_pts, self.flush_map()])
        if self.explore is not None:
            self.explore.note_map_points(new_pts)

        sp = Setpoint((float(out.setpoint_xy_m[0]), float(out.setpoint_xy_m[1]),
                       float(self.z_hold)), wrap_2pi(out.yaw_sp_rad),
                      (float(out.acc_ff_xy_m_s2[0]), float(out.acc_ff_xy_m_s2[1]), 0.0),
                      (float(out.vel_ff_xy_m_s[0]), float(out.vel_ff_xy_m_s[1]), 0.0),
                      float(out.yaw_rate_ff_rad_s))
        self.last_setpoint = sp
        cn_vec = None if out.contact_normal_body is None else tuple(out.contact_normal_body)
        lam_vec = None if out.move_dir_body is None else tuple(out.move_dir_body)
        self.last_wrench = WrenchEstimate(
            (float(f_body[0]), float(f_body[1])), (float(f_world[0]), float(f_world[1])),
            tuple(float(v) for v in cov_b.ravel()), (float(f_filt[0]), float(f_filt[1])),
            self.estimator.source_label, 0 if arm_f is None else arm_f.n_ok)
        return StepOutput(sp, out.state, new_pts, self.last_wrench, events, out.end_reason,
                          cn_vec, lam_vec, yaw_rate_f)


def is_finite_setpoint(sp: Setpoint | None) -> bool:
    return sp is not None and all(math.isfinite(v) for v in (*sp.pos_enu_m, sp.yaw_rad))
