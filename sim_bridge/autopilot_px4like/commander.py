"""PX4's commander as the sim autopilot plays it: modes, arming, take-off, land, offboard.

No sockets here: the process (:mod:`.node`) hands it decoded commands and setpoints and
calls :meth:`Commander.height_step` after every physics step and :meth:`Commander.check`
once per chunk of steps; it speaks back through ``statustext`` and ``on_armed``.

Vertical axis. The physics is planar (it flies at ``body_z_m``); height is a model of its
own: on the ground the vehicle is frozen (height 0, the plant stepped ``grounded``);
take-off climbs at MPC_TKO_SPEED to the take-off altitude; in the air the height tracks
its target first-order (time constant 0.5 s, at most MPC_Z_VEL_MAX_UP/DN); land descends
at MPC_LAND_SPEED and disarms at touchdown.

Rules (PX4 1.15's, as far as a planar vehicle without RC has them):

* arm: landed and local position valid; disarm in the air only forced (param2 = 21196);
  take-off: armed, local position valid, altitude 0.1..10 m (param7 above home, else
  MIS_TAKEOFF_ALT); AUTO.MISSION/RTL/READY are denied (no mission, no global position).
* OFFBOARD is entered only while SET_POSITION_TARGET_LOCAL_NED has streamed at > 2 Hz for
  >= 1 s (sim time).
* Offboard loss: no setpoint for COM_OF_LOSS_T (1 s) -> COM_OBL_RC_ACT's mode (0 Position,
  the default, as real PX4 1.15 measured: Position about 1.05 s after the last setpoint;
  1 Altitude, 2 Manual, 3 Return = Land here (no global position), 4 Land, 5 Hold,
  6 Terminate and 7 Disarm = disarm) + a STATUSTEXT.
* No RC input: the sim has no RC unless a pilot switched the mode (the control channel's
  ``mode``). A mode flown with sticks (Manual, Altitude, Position, Stabilized, Acro) held
  without RC for COM_FAIL_ACT_T (5 s) in the air becomes Land (descend at MPC_LAND_SPEED,
  disarm on touchdown): after an offboard loss with COM_OBL_RC_ACT 0 the vehicle lands and
  disarms about 7.5 s after the last setpoint from 0.7 m (PX4 1.15 measured about 10 s:
  its land detector takes the rest).
* Auto-disarm: COM_DISARM_PRFLT (10 s armed on the ground without taking off),
  COM_DISARM_LAND (2 s after a touchdown outside LAND mode).
* Modes flown with sticks, with a pilot's RC, hold position and height.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from snamd.frames import yaw_ned_to_enu

from ..plant import Plant
from .modes import (
    MAIN_ACRO,
    MAIN_ALTCTL,
    MAIN_AUTO,
    MAIN_MANUAL,
    MAIN_OFFBOARD,
    MAIN_POSCTL,
    MAIN_STABILIZED,
    MANUAL_CONTROL_MAINS,
    MODE_ALTCTL,
    MODE_HOLD,
    MODE_LAND,
    MODE_MANUAL,
    MODE_OFFBOARD,
    MODE_POSCTL,
    MODE_TAKEOFF,
    SUB_AUTO_LAND,
    SUB_AUTO_LOITER,
    SUB_AUTO_TAKEOFF,
    Mode,
    px4_mode_name,
)

log = logging.getLogger("sim_bridge.mavlink_autopilot")

_M = mavlink
ON_GROUND, IN_AIR = _M.MAV_LANDED_STATE_ON_GROUND, _M.MAV_LANDED_STATE_IN_AIR
TAKEOFF, LANDING = _M.MAV_LANDED_STATE_TAKEOFF, _M.MAV_LANDED_STATE_LANDING
ACCEPTED, DENIED = _M.MAV_RESULT_ACCEPTED, _M.MAV_RESULT_DENIED

FORCE_DISARM_MAGIC = 21196
HEIGHT_TAU_S = 0.5
OFFBOARD_MIN_RATE_HZ = 2.0
OFFBOARD_MIN_STREAM_S = 1.0
OFFBOARD_MAX_GAP_S = 0.5

# COM_OBL_RC_ACT -> (mode, name); None = disarm (Terminate, Disarm)
OFFBOARD_LOSS_ACTIONS: dict[int, tuple[Mode | None, str]] = {
    0: (MODE_POSCTL, "Position"), 1: (MODE_ALTCTL, "Altitude"), 2: (MODE_MANUAL, "Manual"),
    3: (MODE_LAND, "Land (no Return without global position)"), 4: (MODE_LAND, "Land"),
    5: (MODE_HOLD, "Hold"), 6: (None, "Terminate"), 7: (None, "Disarm")}

_MASK_X, _MASK_Y, _MASK_Z = 1, 2, 4
_MASK_VX, _MASK_VY, _MASK_VZ = 8, 16, 32
_MASK_AX, _MASK_AY = 64, 128
_MASK_FORCE, _MASK_YAW, _MASK_YAW_RATE = 512, 1024, 2048

Result = tuple[int, str]


def finite(*vals: float) -> bool:
    return all(math.isfinite(v) for v in vals)


@dataclass
class Setpoint:
    """The last SET_POSITION_TARGET_LOCAL_NED, converted to ENU; None = not controlled."""

    pos_xy_enu: tuple[float, float] | None
    height_m: float | None
    vel_xy_enu: tuple[float, float] | None
    vel_up_m_s: float | None
    acc_xy_enu: tuple[float, float] | None
    yaw_enu: float | None
    yaw_rate_enu: float | None


def setpoint_from_message(m: Any, ground_z_ned_m: float,
                          warn: Callable[[str, str], None]) -> Setpoint | None:
    """SET_POSITION_TARGET_LOCAL_NED -> :class:`Setpoint` (ENU, height above ground), or
    None for what PX4 would not fly (another frame, a force setpoint)."""
    if m.coordinate_frame != _M.MAV_FRAME_LOCAL_NED:
        warn(f"frame{m.coordinate_frame}", f"SET_POSITION_TARGET_LOCAL_NED in frame "
             f"{m.coordinate_frame} ignored (only MAV_FRAME_LOCAL_NED = 1)")
        return None
    mask = int(m.type_mask)
    if mask & _MASK_FORCE:
        warn("force", "SET_POSITION_TARGET_LOCAL_NED force setpoints ignored")
        return None

    def use(bits: int, *vals: float) -> bool:
        return not (mask & bits) and finite(*vals)

    pos_xy = (float(m.y), float(m.x)) if use(_MASK_X | _MASK_Y, m.x, m.y) else None
    height = ground_z_ned_m - float(m.z) if use(_MASK_Z, m.z) else None
    vel_xy = (float(m.vy), float(m.vx)) if use(_MASK_VX | _MASK_VY, m.vx, m.vy) else None
    vel_up = -float(m.vz) if use(_MASK_VZ, m.vz) else None
    acc_xy = (float(m.afy), float(m.afx)) if use(_MASK_AX | _MASK_AY, m.afx, m.afy) else None
    yaw = yaw_ned_to_enu(float(m.yaw)) if use(_MASK_YAW, m.yaw) else None
    rate = -float(m.yaw_rate) if use(_MASK_YAW_RATE, m.yaw_rate) else None
    if pos_xy is None and vel_xy is None:
        warn("nopos", "setpoint without x/y position or velocity: holding x/y")
    return Setpoint(pos_xy, height, vel_xy, vel_up, acc_xy, yaw, rate)


class Commander:
    """The vehicle's mode, arming and height, and the offboard rules."""

    def __init__(self, plant: Plant, params: dict[str, float], takeoff_alt_m: float, *,
                 position_valid: Callable[[], bool],
                 statustext: Callable[[int, str], None],
                 on_armed: Callable[[], None]):
        self.plant = plant
        self.ap = plant.controller
        self.params = params
        self._position_valid = position_valid
        self._statustext = statustext
        self._on_armed = on_armed
        self.main_mode, self.sub_mode = MODE_HOLD
        self.armed = False
        self.landed_state = ON_GROUND
        self.height_m = 0.0
        self.vel_up_m_s = 0.0
        self._h_target = 0.0
        self._takeoff_alt = takeoff_alt_m
        self._armed_at: float | None = None
        self._touchdown_at: float | None = None
        self._has_flown = False
        self.rc_present = False          # a pilot's mode switch says there is RC
        self._no_rc_since: float | None = None
        # offboard
        self.sp: Setpoint | None = None
        self._sp_times: deque[float] = deque()
        self._sp_stream_start: float | None = None
        self._sp_last: float | None = None
        # (sim time of the last setpoint, sim time of the failsafe) per offboard loss
        self.offboard_losses: list[tuple[float | None, float]] = []
        self.offboard_start_sim_s: float | None = None   # first entry: the mission start
        self.offboard_entries: list[float] = []

    # ------------------------------------------------------------------ state
    @property
    def t_s(self) -> float:
        return self.plant.t_s

    @property
    def mode(self) -> Mode:
        return self.main_mode, self.sub_mode

    @property
    def mode_name(self) -> str:
        return px4_mode_name(self.main_mode, self.sub_mode)

    @property
    def offboard(self) -> bool:
        return self.main_mode == MAIN_OFFBOARD

    @property
    def grounded(self) -> bool:
        return self.landed_state == ON_GROUND

    # ------------------------------------------------------------------ height model
    def height_step(self, t: float, dt: float) -> None:
        """After the physics step that started at ``t``: the height model's step."""
        ls = self.landed_state
        if ls == ON_GROUND:
            self.height_m, self.vel_up_m_s = 0.0, 0.0
            return
        if ls == TAKEOFF:
            v = self.params["MPC_TKO_SPEED"]
            dh = self._takeoff_alt - self.height_m
            if abs(dh) > v * dt:
                self.height_m += math.copysign(v * dt, dh)
                self.vel_up_m_s = math.copysign(v, dh)
            else:
                self.height_m = self._takeoff_alt
                self.vel_up_m_s = 0.0
                self._h_target = self._takeoff_alt
                self.landed_state = IN_AIR
                log.info("take-off altitude %.2f m reached", self._takeoff_alt)
                if self.mode == MODE_TAKEOFF:
                    self.set_mode(MODE_HOLD, "take-off complete")
            return
        if ls == LANDING:
            v = -self.params["MPC_LAND_SPEED"]
        else:
            vz_cmd = self.sp.vel_up_m_s if (
                self.offboard and self.sp is not None and self.sp.height_m is None) else None
            v = vz_cmd if vz_cmd is not None else (self._h_target - self.height_m) / HEIGHT_TAU_S
            v = max(-self.params["MPC_Z_VEL_MAX_DN"], min(self.params["MPC_Z_VEL_MAX_UP"], v))
        self.vel_up_m_s = v
        self.height_m += v * dt
        if self.height_m <= 0.0 and v <= 0.0:
            self._touchdown(t)

    def _touchdown(self, t: float) -> None:
        self.height_m, self.vel_up_m_s = 0.0, 0.0
        self.landed_state = ON_GROUND
        self._touchdown_at = t
        self._hold_xy()
        log.info("touchdown at sim %.2f s", t)
        self._statustext(_M.MAV_SEVERITY_INFO, "Landing detected")
        if self.mode == MODE_LAND and self.armed:
            self.disarm("landed")

    # ------------------------------------------------------------------ per chunk
    def check(self) -> None:
        """Per-chunk rules: offboard loss, velocity-only setpoints, no RC, auto-disarm,
        lift-off."""
        t = self.t_s
        if self.offboard:
            loss_t = self.params["COM_OF_LOSS_T"]
            if self._sp_last is None or t - self._sp_last > loss_t:
                self._offboard_lost(t, loss_t)
            elif self.sp is not None and (self.sp.pos_xy_enu is None
                                          or (self.sp.yaw_enu is None
                                              and self.sp.yaw_rate_enu is not None)):
                self._apply_setpoint()
        if self._no_rc_since is not None and self.landed_state != ON_GROUND \
                and t - self._no_rc_since >= self.params["COM_FAIL_ACT_T"]:
            log.warning("no RC input in %s for COM_FAIL_ACT_T %g s -> Land", self.mode_name,
                        self.params["COM_FAIL_ACT_T"])
            self._statustext(_M.MAV_SEVERITY_WARNING, "Failsafe: no RC input, landing")
            self.land("no RC input")
        if self.armed and self.landed_state == ON_GROUND:
            if self.offboard and self.sp is not None and self.sp.height_m is not None \
                    and self.sp.height_m > 0.05:
                self._liftoff(self.sp.height_m)
            elif self._sp_up_velocity() > 0.05:
                self._liftoff(self.height_m)
            else:
                prf = self.params["COM_DISARM_PRFLT"]
                if not self._has_flown and self._armed_at is not None and prf > 0 \
                        and t - self._armed_at > prf:
                    self.disarm(f"no take-off within COM_DISARM_PRFLT {prf:g} s")
                elif self._has_flown and self._touchdown_at is not None \
                        and t - self._touchdown_at > self.params["COM_DISARM_LAND"]:
                    self.disarm("landed (COM_DISARM_LAND)")

    def _offboard_lost(self, t: float, loss_t: float) -> None:
        action = int(self.params["COM_OBL_RC_ACT"])
        mode, name = OFFBOARD_LOSS_ACTIONS.get(action, OFFBOARD_LOSS_ACTIONS[0])
        log.warning("offboard setpoints lost (none for %.2f s sim) -> %s (COM_OBL_RC_ACT %d)",
                    loss_t, name, action)
        self._statustext(_M.MAV_SEVERITY_WARNING,
                         f"Failsafe: offboard signal lost, {name.split(' ')[0]}")
        self.offboard_losses.append((self._sp_last, t))
        if mode is None:
            self.set_mode(MODE_HOLD, "offboard loss")
            self.disarm(f"offboard loss, {name}")
        elif mode == MODE_LAND:
            self.land("offboard loss")
        else:
            self.set_mode(mode, "offboard loss")

    def _sp_up_velocity(self) -> float:
        if not self.offboard or self.sp is None or self.sp.height_m is not None:
            return 0.0
        return self.sp.vel_up_m_s or 0.0

    def _liftoff(self, h_target: float) -> None:
        self.landed_state = IN_AIR
        self._h_target = h_target
        self._has_flown = True
        self._touchdown_at = None
        self.ap.reset()
        self._apply_setpoint()
        log.info("offboard lift-off towards %.2f m", h_target)

    # ------------------------------------------------------------------ modes
    def set_mode(self, mode: Mode, why: str) -> None:
        old = self.mode
        self.main_mode, self.sub_mode = mode
        if old != mode:
            log.info("mode %s -> %s (%s)", px4_mode_name(*old), px4_mode_name(*mode), why)
        manual = mode[0] in MANUAL_CONTROL_MAINS and not self.rc_present
        if not manual:
            self._no_rc_since = None
        elif old != mode or self._no_rc_since is None:
            self._no_rc_since = self.t_s
        t = self.t_s
        if mode == MODE_OFFBOARD:
            self.offboard_entries.append(t)
            if self.offboard_start_sim_s is None:
                self.offboard_start_sim_s = t
                log.info("offboard entered at sim %.3f s: mission start", t)
            self._apply_setpoint()
        elif mode == MODE_LAND:
            if self.landed_state != ON_GROUND:
                self.landed_state = LANDING
            self._hold_xy()
        elif mode == MODE_TAKEOFF:
            self._hold_xy()
        else:
            self._hold_here()

    def pilot_mode(self, mode: Mode) -> None:
        """A pilot's switch on the RC (the control channel's ``mode``): RC is present."""
        self.rc_present = True
        if mode == MODE_LAND:
            self.land("pilot switch (control channel)")
        else:
            self.set_mode(mode, "pilot switch (control channel)")

    def _hold_xy(self) -> None:
        st = self.plant.state()
        self.ap.set_setpoint(st.pos_xy_m, st.yaw_rad)

    def _hold_here(self) -> None:
        """Hold, Position & co: keep the current position, yaw and height."""
        self._hold_xy()
        if self.landed_state in (LANDING, TAKEOFF):
            self.landed_state = IN_AIR
        self._h_target = self.height_m

    def request_mode(self, main: int, sub: int) -> Result:
        """DO_SET_MODE / SET_MODE."""
        name = px4_mode_name(main, sub)
        if main == MAIN_OFFBOARD:
            if not self.offboard_stream_ok():
                return DENIED, "offboard setpoint stream missing"
            self.set_mode(MODE_OFFBOARD, "commanded")
            return ACCEPTED, name
        if main == MAIN_AUTO:
            if sub == SUB_AUTO_LOITER:
                self.set_mode(MODE_HOLD, "commanded")
                return ACCEPTED, name
            if sub == SUB_AUTO_LAND:
                return self.land()
            if sub == SUB_AUTO_TAKEOFF:
                return self.takeoff(None)
            return DENIED, f"{name} not available (no mission/global position)"
        if main in (MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_ACRO, MAIN_STABILIZED):
            self.set_mode((main, 0), "commanded")
            return ACCEPTED, name
        return DENIED, f"unknown main mode {main}"

    # ------------------------------------------------------------------ commands
    def arm_disarm(self, p: Sequence[float]) -> Result:
        """MAV_CMD_COMPONENT_ARM_DISARM (param1 arm, param2 the force magic)."""
        if not finite(p[0]):
            return DENIED, "non-finite param1"
        if p[0] >= 0.5:
            return self.arm()
        if self.landed_state != ON_GROUND \
                and not (finite(p[1]) and int(round(p[1])) == FORCE_DISARM_MAGIC):
            return DENIED, "in the air (force with param2 = 21196)"
        self.disarm("commanded")
        return ACCEPTED, "disarmed"

    def arm(self) -> Result:
        if self.armed:
            return ACCEPTED, "already armed"
        if self.landed_state != ON_GROUND:
            return DENIED, "not landed"
        if not self._position_valid():
            return DENIED, "local position invalid"
        self.armed = True
        self._armed_at = self.t_s
        self._has_flown = False
        self._touchdown_at = None
        log.info("armed at sim %.2f s", self.t_s)
        self._statustext(_M.MAV_SEVERITY_INFO, "Armed by external command")
        self._on_armed()
        return ACCEPTED, "armed"

    def disarm(self, why: str) -> None:
        if not self.armed:
            return
        self.armed = False
        self._armed_at = None
        log.info("disarmed at sim %.2f s (%s)", self.t_s, why)
        self._statustext(_M.MAV_SEVERITY_INFO, f"Disarmed ({why})"[:50])
        if self.landed_state != ON_GROUND:   # forced in the air: falls
            self._touchdown(self.t_s)

    def takeoff(self, alt_m: float | None) -> Result:
        if not self.armed:
            return DENIED, "not armed"
        if not self._position_valid():
            return DENIED, "local position invalid"
        alt = self.params["MIS_TAKEOFF_ALT"] if alt_m is None else alt_m
        if not 0.1 <= alt <= 10.0:
            return DENIED, f"take-off altitude {alt:g} m outside 0.1..10"
        self._takeoff_alt = alt
        if self.landed_state == ON_GROUND:
            self.ap.reset()
            self._has_flown = True
            self._touchdown_at = None
        self.landed_state = TAKEOFF
        self.set_mode(MODE_TAKEOFF, f"take-off to {alt:.2f} m")
        return ACCEPTED, f"take-off to {alt:.2f} m"

    def land(self, why: str = "land command") -> Result:
        self.set_mode(MODE_LAND, why)
        if self.landed_state == ON_GROUND and self.armed:
            self.disarm("land on the ground")
        return ACCEPTED, "landing"

    # ------------------------------------------------------------------ setpoints
    def offboard_stream_ok(self) -> bool:
        """PX4's entry condition as specified: setpoints at > 2 Hz for >= 1 s (sim)."""
        t = self.t_s
        if self._sp_stream_start is None or self._sp_last is None:
            return False
        if t - self._sp_last > OFFBOARD_MAX_GAP_S:
            return False
        if t - self._sp_stream_start < OFFBOARD_MIN_STREAM_S:
            return False
        recent = sum(1 for x in self._sp_times if t - x <= 1.0)
        return recent > OFFBOARD_MIN_RATE_HZ * 1.0

    def on_setpoint(self, sp: Setpoint) -> None:
        """A new offboard setpoint: the stream's timing, and flown at once in OFFBOARD."""
        self.sp = sp
        t = self.t_s
        if self._sp_last is None or t - self._sp_last > OFFBOARD_MAX_GAP_S:
            self._sp_stream_start = t
            self._sp_times.clear()
        self._sp_last = t
        self._sp_times.append(t)
        while self._sp_times and t - self._sp_times[0] > 1.5:
            self._sp_times.popleft()
        if self.offboard:
            self._apply_setpoint()

    def _apply_setpoint(self) -> None:
        """Hand the offboard setpoint (ENU) to the emulated controller and height model."""
        sp = self.sp
        if sp is None or not self.offboard:
            return
        st = self.plant.state()
        cur_sp = self.ap.setpoint
        if sp.pos_xy_enu is not None:
            pos = sp.pos_xy_enu
        elif sp.vel_xy_enu is not None:
            pos = (float(st.pos_xy_m[0]), float(st.pos_xy_m[1]))
        else:
            pos = (cur_sp[0], cur_sp[1]) if cur_sp is not None else tuple(st.pos_xy_m)
        if sp.yaw_enu is not None:
            yaw = sp.yaw_enu
        elif sp.yaw_rate_enu is not None:
            yaw = float(st.yaw_rad)
        else:
            yaw = cur_sp[2] if cur_sp is not None else float(st.yaw_rad)
        self.ap.set_setpoint(pos, yaw, sp.acc_xy_enu, sp.vel_xy_enu, sp.yaw_rate_enu or 0.0)
        if sp.height_m is not None and self.landed_state != ON_GROUND:
            self._h_target = sp.height_m     # below 0 descends to a touchdown
        elif sp.height_m is None:
            self._h_target = self.height_m
