"""Arm neutral-angle calibration on the ground, and writing the result into the config file.

:func:`calibrate_arms` samples a running :class:`~snamd.imu_arms.ArmSource` while the vehicle
stands still and returns each arm's mean angle (degrees) via
:func:`snamd.calibration.neutral_from_samples` (which refuses a moving arm, too few samples
or a rest angle beyond the stop). It also refuses when the vehicle moves (body rate above
``max_gyro_rad_s``, or its attitude drifting more than ``max_attitude_change_deg``), when the
autopilot's attitude is missing, or when a BNO055's gyroscope is not calibrated.

With the BNO055 source the rest angle is *defined* by its heading alignment (see
snamd/arm_bend.py: a level vehicle cannot separate the IMU's own heading reference from the
arm's rest angle), so on the drone this mainly checks that the arms are still, alive and
calibrated, and measures the drift since the alignment; with an absolute source (the sim's
feed, an encoder) it measures the rest angles themselves.

:func:`write_neutral_to_config` updates ``vehicle.arm_neutral_deg`` in a YAML file,
atomically (temp file + fsync + rename). The file is re-serialised: other keys and values
are kept, comments and formatting are lost.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import os
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import yaml

from .calibration import CalibrationError, neutral_from_samples
from .config import ConfigError, config_from_dict, read_yaml
from .imu_arms import ArmSource, ArmSourceError, Quat
from .map_writer import fsync_dir

log = logging.getLogger(__name__)

AttitudeSample = tuple[Quat, float]     # (q_wb w,x,y,z body FLU -> world ENU, |gyro| rad/s)


def _quat_angle_deg(a: Sequence[float], b: Sequence[float]) -> float:
    dot = abs(sum(x * y for x, y in zip(a, b, strict=True)))
    na = math.sqrt(sum(x * x for x in a))
    nb = math.sqrt(sum(x * x for x in b))
    return math.degrees(2.0 * math.acos(min(1.0, dot / (na * nb))))


def calibrate_arms(source: ArmSource, attitude: Callable[[], AttitudeSample | None], *,
                   duration_s: float = 3.0, rate_hz: float = 50.0,
                   sleep: Callable[[float], Any] = time.sleep,
                   monotonic: Callable[[], float] = time.monotonic,
                   min_calib_status: int | None = 1, n_arms: int = 4,
                   warmup_s: float = 5.0, max_gyro_rad_s: float = 0.05,
                   max_attitude_change_deg: float = 1.0, max_std_deg: float = 0.6,
                   range_deg: float = 30.0) -> tuple[float, ...]:
    """Neutral angle of each arm, degrees (CCW positive, relative to the body).

    ``source`` must be started. ``attitude()`` returns the autopilot's latest attitude and
    body-rate norm, or None if it has none. Waits up to ``warmup_s`` for every arm to
    deliver (sensor initialisation takes ~1 s), then samples for ``duration_s``. Raises
    :class:`CalibrationError` (one line) if anything is not still, alive or calibrated.
    """
    period = 1.0 / rate_hz
    t_end_warmup = monotonic() + warmup_s
    while True:
        att = attitude()
        arms = source.latest(att[0], monotonic()) if att is not None else None
        if arms is not None and all(a is not None for a in arms.angle_rad):
            break
        if monotonic() >= t_end_warmup:
            break                      # the sampling below reports what is missing
        sleep(period)

    samples: list[tuple[float | None, ...]] = []
    q_first: Quat | None = None
    no_attitude = 0
    n_ticks = 0
    t0 = monotonic()
    while monotonic() - t0 < duration_s:
        n_ticks += 1
        att = attitude()
        if att is None:
            no_attitude += 1
            samples.append((None,) * n_arms)
            sleep(period)
            continue
        q, gyro = att
        if not math.isfinite(gyro) or gyro > max_gyro_rad_s:
            raise CalibrationError(f"calibration: the vehicle is moving (body rate {gyro:.3f} "
                                   f"rad/s > {max_gyro_rad_s:g}); keep it still on the ground")
        if q_first is None:
            q_first = q
        elif (d := _quat_angle_deg(q_first, q)) > max_attitude_change_deg:
            raise CalibrationError(f"calibration: the vehicle's attitude changed by {d:.1f} deg "
                                   f"(> {max_attitude_change_deg:g}); keep it still on the "
                                   "ground")
        arms = source.latest(q, monotonic())
        if arms is None:
            samples.append((None,) * n_arms)
        else:
            row = tuple(arms.angle_rad) + (None,) * (n_arms - len(arms.angle_rad))
            samples.append(row[:n_arms])
        sleep(period)
    if n_ticks and no_attitude > n_ticks // 2:
        raise CalibrationError(f"calibration: no attitude from the autopilot in {no_attitude} "
                               f"of {n_ticks} samples; is PX4 connected?")

    health = source.health()
    if min_calib_status is not None:
        for st in health.arms:
            if st.calib is not None and st.calib.gyr < min_calib_status:
                raise CalibrationError(
                    f"{st.label}: BNO055 gyroscope not calibrated (CALIB_STAT gyr "
                    f"{st.calib.gyr} < {min_calib_status}); leave the vehicle still for a few "
                    "seconds and retry")
    min_samples = max(5, int(0.5 * duration_s * rate_hz))
    try:
        return neutral_from_samples(samples, max_std_deg=max_std_deg, min_samples=min_samples,
                                    max_abs_deg=range_deg)
    except CalibrationError as e:
        msg = str(e)
        for st in health.arms:
            if msg.startswith(f"arm {st.index}:") and st.last_error:
                msg = f"{st.label}{msg[len(f'arm {st.index}'):]} (last error: {st.last_error})"
        raise CalibrationError(msg) from None


def write_neutral_to_config(path: str | Path, neutral_deg: Sequence[float]) -> None:
    """Set ``vehicle.arm_neutral_deg`` in the YAML file at ``path`` (created if missing).

    Other keys are kept; comments and formatting are lost (the file is re-serialised). The
    result is validated as a config before it replaces the file atomically. Raises
    :class:`~snamd.config.ConfigError` (one line).
    """
    p = Path(path)
    data: Any = read_yaml(p) if p.exists() else {}
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: expected a mapping at the top level")
    vehicle = data.get("vehicle")
    if vehicle is None:
        vehicle = {}
    if not isinstance(vehicle, dict):
        raise ConfigError(f"{p}: vehicle: expected a mapping")
    vals = [round(float(v), 3) for v in neutral_deg]
    if not all(math.isfinite(v) for v in vals):
        raise ConfigError(f"{p}: vehicle.arm_neutral_deg: non-finite value in {vals}")
    data["vehicle"] = {**vehicle, "arm_neutral_deg": vals}
    core = {k: v for k, v in data.items() if k not in ("daemon", "arms")}
    try:
        config_from_dict(core)
    except ConfigError as e:
        raise ConfigError(f"{p}: not written: {e}") from None
    text = yaml.safe_dump(data, sort_keys=False, default_flow_style=None)
    directory = p.parent if str(p.parent) else Path(".")
    mode = p.stat().st_mode & 0o777 if p.exists() else 0o644
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=directory)
    except OSError as e:
        raise ConfigError(f"{p}: cannot write ({e.strerror or e})") from None
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, p)
    except OSError as e:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise ConfigError(f"{p}: cannot write ({e.strerror or e})") from None
    try:
        fsync_dir(directory)
    except OSError as e:  # some filesystems cannot fsync a directory; the rename is done
        log.debug("%s: directory fsync failed: %s", directory, e)


def fail(msg: str, code: int) -> int:
    """One-line error on stderr, as every snamd command reports them; the exit code."""
    print(f"snamd: error: {msg}", file=sys.stderr)
    return code


def _load_for_calibration(args: argparse.Namespace):
    """The daemon config with arm sensors to calibrate, or the exit code (2) why not."""
    from .daemon_config import load_daemon_config

    try:
        cfg = load_daemon_config(args.config)
    except ConfigError as e:
        return fail(str(e), 2)
    if cfg.arms.source == "none":
        return fail(f"{args.config}: arms.source is none: no arm sensors to calibrate", 2)
    return cfg


def cmd_calibrate_arms(args: argparse.Namespace,
                       attitude_provider: Callable[[], AttitudeSample | None]) -> int:
    """``snamd calibrate-arms --config FILE [--duration S] [--dry-run]``.

    Loads the daemon config (``arms:`` + ``vehicle:``), starts the arm source, calibrates,
    prints the table and writes ``vehicle.arm_neutral_deg`` back (unless ``--dry-run``).
    Exit 0 done, 1 refused (the reason printed), 2 bad configuration.
    """
    from .imu_arms import make_arm_source

    cfg = _load_for_calibration(args)
    if isinstance(cfg, int):
        return cfg
    veh = cfg.snam.vehicle
    n = len(veh.arm_azimuth_deg)
    src = make_arm_source(cfg.arms, n, neutral_deg=veh.arm_neutral_deg,
                          range_deg=veh.arm_range_deg)
    assert src is not None
    try:
        src.start()
    except ArmSourceError as e:
        return fail(str(e), 1)
    try:
        neutral = calibrate_arms(src, attitude_provider,
                                 duration_s=float(getattr(args, "duration", None) or 3.0),
                                 min_calib_status=cfg.arms.min_gyro_calib, n_arms=n,
                                 range_deg=veh.arm_range_deg)
    except CalibrationError as e:
        for ev in src.drain_events():
            print(f"  {ev}")
        return fail(str(e), 1)
    finally:
        src.close()
    print("arm  neutral_deg  (was)")
    for i, (new, old) in enumerate(zip(neutral, veh.arm_neutral_deg, strict=True)):
        print(f"{i:3d}  {new:+10.2f}  ({old:+.2f})")
    if getattr(args, "dry_run", False):
        print("dry run: config not written")
        return 0
    try:
        write_neutral_to_config(args.config, neutral)
    except ConfigError as e:
        return fail(str(e), 1)
    print(f"wrote vehicle.arm_neutral_deg to {args.config} (comments in the file are not kept)")
    return 0


def calibrate_arms_over_mavlink(args: argparse.Namespace) -> int:
    """``snamd calibrate-arms``: the body attitude comes from PX4 over MAVLink.

    Connects as the daemon does (``daemon.connection`` or ``--connection``), refuses while
    the vehicle is armed or in the air, and runs :func:`cmd_calibrate_arms` on a worker
    thread with the newest PX4 attitude and body-rate norm as the attitude provider.
    """
    import asyncio

    import numpy as np

    from .frames import quat_ned_frd_to_enu_flu
    from .mavlink_io import Landed, LinkError, MavlinkLink

    fc = _load_for_calibration(args)
    if isinstance(fc, int):
        return fc
    url = getattr(args, "connection", None) or fc.daemon.connection

    async def run() -> int:
        link = MavlinkLink(url, rate_hz=fc.daemon.telemetry_rate_hz)
        try:
            await link.connect(fc.daemon.connect_timeout_s)
            await link.start_telemetry()
            t_end = time.monotonic() + 10.0
            while link.tel.q_ned_frd is None or link.tel.landed == Landed.UNKNOWN:
                if time.monotonic() > t_end:
                    return fail("no attitude / landed state from PX4 within 10 s", 1)
                await asyncio.sleep(0.05)
            if link.tel.armed or link.tel.landed != Landed.ON_GROUND:
                return fail("calibrate the arms on the ground, disarmed "
                            f"(armed: {link.tel.armed}, {link.tel.landed.value})", 1)

            def attitude() -> AttitudeSample | None:
                q, rates = link.tel.q_ned_frd, link.tel.rates_frd_rad_s
                if q is None or link.odometry_age_s() > 0.5 or \
                        not all(math.isfinite(v) for v in (*q, *rates)):
                    return None
                q_wb = tuple(float(v) for v in quat_ned_frd_to_enu_flu(np.asarray(q)))
                return q_wb, float(np.linalg.norm(rates))

            return await asyncio.to_thread(cmd_calibrate_arms, args, attitude)
        except LinkError as e:
            return fail(str(e), 1)
        finally:
            await link.close()

    return asyncio.run(run())
