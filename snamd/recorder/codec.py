"""The flight recording's format: topics, their JSON Schemas and the JSON codec.

Pure: no files. :mod:`snamd.recorder.writer` writes these messages into an MCAP file,
:mod:`snamd.recorder.reader` reads them back; each message's encoder and decoder sit here,
beside its schema, so the two ends cannot drift apart.

File format
-----------
MCAP (https://mcap.dev/spec), header profile ``snamd``, zstd-compressed chunks, JSON
messages (``message_encoding: json``) with a JSON Schema per channel (``schema_encoding:
jsonschema``, schema names ``snamd.<Name>``). Log time = publish time = the core's ``t_s``
in nanoseconds (clamped at 0); wall time appears only in the meta message. Every message
carries a ``seq`` (per topic) so a step can refer to its inputs. Topics:

* ``/snamd/meta`` (``snamd.Meta``), once, first: ``format`` = ``snamd-flight-recording``,
  ``format_version`` (1), ``snamd_version``, ``source`` (sim / demo / daemon), ``profile``,
  ``config`` (:func:`snamd.config.config_to_dict`, including the calibrated
  ``vehicle.arm_neutral_deg`` actually flown), ``world``, ``start_wall_time_unix_s``,
  ``start_wall_time_iso`` and whatever the caller's ``meta`` adds (e.g. ``seed``).
* ``/snamd/odometry`` (``snamd.Odometry``): ``seq, t_s, pos_enu_m, vel_enu_m_s, q_wb,
  yaw_rate_rad_s`` and ``specific_force_body_m_s2`` (absent or null: no accelerometer);
  written when the sample differs from the last one written.
* ``/snamd/arms`` (``snamd.ArmAngles``): ``seq, t_s, angle_rad`` (null = missing sensor);
  absent for a tick whose arms were None; written when it differs from the last one.
* ``/snamd/step`` (``snamd.Step``), one per ``Core.step``: ``seq, t_s, armed, odom_seq,
  arms_seq`` (null: no arms) and the outputs ``setpoint`` (or null), ``state``,
  ``state_id``, ``wrench``, ``new_map_points`` ([[x, y, z], ...]), ``events``,
  ``end_reason``, ``contact_normal_body``, ``move_dir_body``, ``yaw_rate_filtered_rad_s``.
* ``/snamd/control`` (``snamd.Control``): ``seq, t_s, op`` = ``stop`` (with ``reason``) or
  ``flush`` (with the ``points`` ``Core.flush_map`` returned): calls into the core that are
  inputs too.
* ``/snamd/events`` (``snamd.Event``): ``seq, t_s, kind, text``: link and mode events of
  the caller, and the recorder's own (kind ``recorder``: dropped records, size limit).

Floats are written with Python's shortest round-trip repr, so every value reads back bit
for bit. JSON has no NaN or infinity: a non-finite number is written as the *string*
``"nan"``, ``"inf"`` or ``"-inf"`` where the schema says number (the reader turns them back).
"""

from __future__ import annotations

import enum
import json
import math
from typing import Any

import numpy as np

from ..types import ArmAngles, EndReason, Odometry, Setpoint, State, StepOutput, WrenchEstimate

FORMAT = "snamd-flight-recording"
FORMAT_VERSION = 1
MCAP_PROFILE = "snamd"
RECORDING_NAME = "recording.mcap"       # beside map.ply in a mission folder (as the daemon)

T_META, T_ODOM, T_ARMS = "/snamd/meta", "/snamd/odometry", "/snamd/arms"
T_STEP, T_CONTROL, T_EVENTS = "/snamd/step", "/snamd/control", "/snamd/events"


# --------------------------------------------------------------------------- errors


class RecordingError(ValueError):
    """A file that is not a readable snamd recording; ``str()`` is one line naming it."""


class RecorderError(OSError):
    """The recording file could not be created; ``str()`` is one line naming it."""


# --------------------------------------------------------------------------- JSON


_NONFINITE = {"nan": math.nan, "inf": math.inf, "-inf": -math.inf}


def _finite_or_tag(x: float) -> float | str:
    if math.isfinite(x):
        return x
    return "nan" if math.isnan(x) else ("inf" if x > 0 else "-inf")


def _clean(obj: Any) -> Any:
    """Non-finite floats -> "nan"/"inf"/"-inf" (the slow path, only when one occurs)."""
    if isinstance(obj, float):
        return _finite_or_tag(obj)
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _clean(obj.tolist())
    if isinstance(obj, np.floating):
        return _finite_or_tag(float(obj))
    return obj


def _default(obj: Any) -> Any:
    """Plain values for what json cannot write (float32 widens to float64 exactly)."""
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.floating):
        return float(obj)
    if isinstance(obj, (np.integer, np.bool_)):
        return obj.item()
    if isinstance(obj, enum.Enum):
        return obj.value
    raise TypeError(f"cannot record a {type(obj).__name__}")


_ENC_STRICT = json.JSONEncoder(allow_nan=False, separators=(",", ":"), default=_default)


def encode_meta(meta: dict[str, Any]) -> bytes:
    """The meta record: like :func:`dumps`, and anything else json cannot write as ``str``."""
    return json.dumps(_clean(meta), allow_nan=False, default=str,
                      separators=(",", ":")).encode()


def dumps(obj: Any) -> bytes:
    """Compact JSON, floats exact, non-finite numbers as tagged strings."""
    try:
        return _ENC_STRICT.encode(obj).encode()
    except ValueError:  # a NaN/inf somewhere: rare, so the walk is paid only then
        return _ENC_STRICT.encode(_clean(obj)).encode()


def decode_number(v: Any) -> Any:
    """A recorded number back: the tagged non-finite strings become floats."""
    if isinstance(v, str):
        try:
            return _NONFINITE[v]
        except KeyError:
            raise ValueError(f"{v!r} is not a number") from None
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError(f"{v!r} is not a number")
    return v


def _nt(v: Any) -> tuple:
    if not isinstance(v, list):
        raise ValueError(f"{v!r} is not a list")
    return tuple(decode_number(x) for x in v)


def _nt_opt(v: Any) -> tuple | None:
    return None if v is None else _nt(v)


def decode_points(v: Any) -> np.ndarray:
    if not v:
        return np.zeros((0, 3))
    arr = np.array([[decode_number(c) for c in row] for row in v], dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"points must be [[x, y, z], ...], got shape {arr.shape}")
    return arr


# --------------------------------------------------------------------------- schemas

_NUM = {"type": "number", "description": "non-finite values are the strings nan, inf, -inf"}
_INT = {"type": "integer"}


def _vec(n: int, desc: str = "") -> dict[str, Any]:
    d: dict[str, Any] = {"type": "array", "items": _NUM, "minItems": n, "maxItems": n}
    if desc:
        d["description"] = desc
    return d


def _opt(schema: dict[str, Any]) -> dict[str, Any]:
    return {"anyOf": [schema, {"type": "null"}]}


def _obj(title: str, props: dict[str, Any], desc: str = "",
         optional: tuple[str, ...] = ()) -> dict[str, Any]:
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title,
            "description": desc, "type": "object", "properties": props,
            "required": [k for k in props if k not in optional]}


_SETPOINT = {"type": "object", "properties": {
    "pos_enu_m": _vec(3), "yaw_rad": _NUM, "acc_ff_enu_m_s2": _vec(3),
    "vel_ff_enu_m_s": _vec(3), "yaw_rate_ff_rad_s": _NUM}}
_WRENCH = {"type": "object", "properties": {
    "f_body_n": _vec(2), "f_world_n": _vec(2), "cov_body_n2": _vec(4, "row-major 2x2"),
    "f_filtered_body_n": _vec(2), "source": {"type": "string"}, "arms_ok": _INT}}
_POINTS = {"type": "array", "items": _vec(3), "description": "world frame (ENU), metres"}

SCHEMAS: dict[str, tuple[str, dict[str, Any]]] = {
    T_META: ("snamd.Meta", {
        "$schema": "https://json-schema.org/draft/2020-12/schema", "title": "snamd.Meta",
        "description": "once, first: what flew, with which configuration",
        "type": "object", "required": ["format", "format_version", "config"],
        "properties": {"format": {"const": FORMAT}, "format_version": _INT,
                       "snamd_version": {"type": "string"}, "source": {"type": "string"},
                       "profile": {"type": "string"}, "config": {"type": "object"},
                       "world": _opt({"type": "string"}),
                       "start_wall_time_unix_s": _NUM,
                       "start_wall_time_iso": {"type": "string"}}}),
    T_ODOM: ("snamd.Odometry", _obj("snamd.Odometry", {
        "seq": _INT, "t_s": _NUM, "pos_enu_m": _vec(3), "vel_enu_m_s": _vec(3),
        "q_wb": _vec(4, "w, x, y, z: body FLU -> world ENU"), "yaw_rate_rad_s": _NUM,
        "specific_force_body_m_s2": _opt(_vec(3, "accelerometer, body FLU"))},
        "core input: vehicle state in ENU/FLU", optional=("specific_force_body_m_s2",))),
    T_ARMS: ("snamd.ArmAngles", _obj("snamd.ArmAngles", {
        "seq": _INT, "t_s": _NUM,
        "angle_rad": {"type": "array", "items": _opt(_NUM),
                      "description": "relative to the body, not minus neutral; null = missing"}},
        "core input: arm angles")),
    T_STEP: ("snamd.Step", _obj("snamd.Step", {
        "seq": _INT, "t_s": _NUM, "armed": {"type": "boolean"},
        "odom_seq": _INT, "arms_seq": _opt(_INT),
        "setpoint": _opt(_SETPOINT), "state": {"type": "string"}, "state_id": _INT,
        "wrench": _WRENCH, "new_map_points": _POINTS,
        "events": {"type": "array", "items": {"type": "string"}},
        "end_reason": _opt({"type": "string"}),
        "contact_normal_body": _opt(_vec(2)), "move_dir_body": _opt(_vec(2)),
        "yaw_rate_filtered_rad_s": _NUM},
        "one Core.step: its inputs by seq, its outputs")),
    T_CONTROL: ("snamd.Control", _obj("snamd.Control", {
        "seq": _INT, "t_s": _NUM, "op": {"enum": ["stop", "flush"]},
        "reason": _opt({"type": "string"}), "points": _opt(_POINTS)},
        "Core.stop(t, reason) and Core.flush_map() calls (core inputs too)")),
    T_EVENTS: ("snamd.Event", _obj("snamd.Event", {
        "seq": _INT, "t_s": _NUM, "kind": {"type": "string"}, "text": {"type": "string"}},
        "link, mode and recorder events")),
}
TOPICS = tuple(SCHEMAS)


# --------------------------------------------------------------------------- messages


def encode_odometry(odom: Odometry) -> dict[str, Any]:
    """The ``snamd.Odometry`` fields but ``seq`` (the writer numbers inputs)."""
    d: dict[str, Any] = {"t_s": odom.t_s, "pos_enu_m": odom.pos_enu_m,
                         "vel_enu_m_s": odom.vel_enu_m_s, "q_wb": odom.q_wb,
                         "yaw_rate_rad_s": odom.yaw_rate_rad_s}
    if odom.specific_force_body_m_s2 is not None:
        d["specific_force_body_m_s2"] = odom.specific_force_body_m_s2
    return d


def encode_arm_angles(arms: ArmAngles) -> dict[str, Any]:
    """The ``snamd.ArmAngles`` fields but ``seq``."""
    return {"t_s": arms.t_s, "angle_rad": arms.angle_rad}


def encode_step(t_s: float, armed: bool, odom_seq: int, arms_seq: int | None,
                res: StepOutput) -> dict[str, Any]:
    """The ``snamd.Step`` fields but ``seq``: the step's inputs by seq, its outputs."""
    sp = res.setpoint
    w = res.wrench
    pts = res.new_map_points
    return {
        "t_s": t_s, "armed": bool(armed), "odom_seq": odom_seq, "arms_seq": arms_seq,
        "setpoint": None if sp is None else {
            "pos_enu_m": sp.pos_enu_m, "yaw_rad": sp.yaw_rad,
            "acc_ff_enu_m_s2": sp.acc_ff_enu_m_s2, "vel_ff_enu_m_s": sp.vel_ff_enu_m_s,
            "yaw_rate_ff_rad_s": sp.yaw_rate_ff_rad_s},
        "state": res.state.name, "state_id": int(res.state),
        "wrench": {"f_body_n": w.f_body_n, "f_world_n": w.f_world_n,
                   "cov_body_n2": w.cov_body_n2, "f_filtered_body_n": w.f_filtered_body_n,
                   "source": w.source, "arms_ok": w.arms_ok},
        "new_map_points": pts.tolist() if len(pts) else [],
        "events": list(res.events),
        "end_reason": None if res.end_reason is None else res.end_reason.value,
        "contact_normal_body": res.contact_normal_body, "move_dir_body": res.move_dir_body,
        "yaw_rate_filtered_rad_s": res.yaw_rate_filtered_rad_s,
    }


def decode_odometry(d: dict) -> Odometry:
    return Odometry(t_s=decode_number(d["t_s"]),
                    pos_enu_m=_nt(d["pos_enu_m"]),  # type: ignore[arg-type]
                    vel_enu_m_s=_nt(d["vel_enu_m_s"]), q_wb=_nt(d["q_wb"]),  # type: ignore
                    yaw_rate_rad_s=decode_number(d["yaw_rate_rad_s"]),
                    specific_force_body_m_s2=_nt_opt(d.get("specific_force_body_m_s2")))


def decode_arm_angles(d: dict) -> ArmAngles:
    a = d["angle_rad"]
    if not isinstance(a, list):
        raise ValueError("angle_rad is not a list")
    return ArmAngles(t_s=decode_number(d["t_s"]),
                     angle_rad=tuple(None if v is None else decode_number(v) for v in a))


def decode_step_output(d: dict) -> StepOutput:
    sp = d["setpoint"]
    setpoint = None if sp is None else Setpoint(
        _nt(sp["pos_enu_m"]), decode_number(sp["yaw_rad"]),  # type: ignore[arg-type]
        _nt(sp["acc_ff_enu_m_s2"]), _nt(sp["vel_ff_enu_m_s"]),  # type: ignore[arg-type]
        decode_number(sp["yaw_rate_ff_rad_s"]))
    w = d["wrench"]
    wrench = WrenchEstimate(_nt(w["f_body_n"]), _nt(w["f_world_n"]),  # type: ignore[arg-type]
                            _nt(w["cov_body_n2"]), _nt(w["f_filtered_body_n"]),  # type: ignore
                            str(w["source"]), int(w["arms_ok"]))
    er = d["end_reason"]
    return StepOutput(setpoint, State[d["state"]], decode_points(d["new_map_points"]), wrench,
                      [str(e) for e in d["events"]], None if er is None else EndReason(er),
                      _nt_opt(d["contact_normal_body"]),  # type: ignore[arg-type]
                      _nt_opt(d["move_dir_body"]),  # type: ignore[arg-type]
                      decode_number(d["yaw_rate_filtered_rad_s"]))

