"""Start a real PX4 SITL (a ``px4_sitl_default`` build) for snamd, wait for it, tear it down.

``Px4Sitl(build).start()`` runs ``bin/px4 -d -i N -w ROOTFS ETC_DIR`` in a fresh working
folder of its own (fresh parameters every run), in a process group of its own, with
SIGTERM sent to it if this process dies (Linux). Parallel runs never meet:

* the instance number N (1..9) is taken under a lock of our own
  (``/tmp/snamd-px4-N.lock``, held while PX4 runs), and skipped if some other PX4 holds
  its own ``/tmp/px4_lock-N``; PX4's ``/tmp/px4-sock-N`` is per instance too;
* PX4 derives its ports from N (``px4-rc.mavlink``): the onboard (companion) link sends
  from udp 14580+N to 14540+N, so snamd listens on ``udpin://127.0.0.1:14540+N``
  (:attr:`Px4Sitl.companion_url`), never on the 14540 of the project's own sim autopilot;
  N > 9 would share 14549, hence 1..9.

Parameters go in through PX4's own hook: ``rcS`` sources ``px4-rc.params`` from PATH
after the airframe, so a file of ``param set`` lines in a folder put first on PATH sets
them (MAV_SYS_ID 1 there too: PX4 would make it N+1).

SIH (``airframe=10040``, ``simulator="sihsim"``, ``model="sihsim_quadx"``) is PX4's own
physics with a simulated GPS: no external simulator, no walls. HIL runs with airframe
10016 and no simulator: PX4 then connects to a simulator on TCP 4560 (sim_bridge.px4.hil).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import re
import shutil
import signal
import subprocess
import tempfile
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from ..child_process import term_with_parent

DEFAULT_BUILD = Path.home() / ".cache" / "snamd" / "px4" / "build" / "px4_sitl_default"
INSTANCES = range(1, 10)
READY_FOR_TAKEOFF = "Ready for takeoff!"
STARTUP_DONE = "Startup script returned successfully"

# What a companion computer on snamd's drone needs of PX4 (docs/raspberry-pi.md lists the
# same for the real vehicle); the SITL gets them as the drone does.
COMPANION_PARAMS: dict[str, float | int] = {
    "MAV_SYS_ID": 1,
    "COM_OF_LOSS_T": 1.0,      # offboard setpoints lost for 1 s ...
    "COM_OBL_RC_ACT": 5,       # ... -> Hold (0, the default, is Position mode: with no RC
}                              # input PX4 then descends and disarms on landing)

# SIH's estimator told what SIH's sensors are (PX4 v1.15 simulator_sih, sensor_baro_sim,
# sensor_gps_sim): with EKF2's defaults (GNSS height, the barometer trusted to 3.5 m, the
# IMU to 0.35 m/s^2 and 0.015 rad/s) the height estimate wandered by 0.5-2.6 m here: in 5
# of 5 cold starts SIH's ground truth still sat on the floor 19 s after arming (PX4 had
# called the take-off done after 5 s), and taking off to 1.5 m it came down to the floor
# mid-mission in 1 of 3. The mission was flown along the floor: every "false contact in
# free air" examined was the floor's friction (SIH zeroes a grounded vehicle's velocity). SIH's
# barometer is its truth plus 1 Pa of white noise (0.08 m, no drift), its GNSS height 0.5 m
# of white noise, its accelerometer 0.5 / 1.7 / 1.4 m/s^2 and gyro 0.14 / 0.07 / 0.03 rad/s
# per sample; so the barometer is the height reference, GNSS height is off, and the IMU
# noise is EKF2's largest allowed. Measured so: the height on the ground still to +-0.1 m,
# the take-off real within 5 s (docs/px4-sitl.md).
SIH_ESTIMATOR_PARAMS: dict[str, float | int] = {
    "EKF2_HGT_REF": 0,         # barometric height reference
    "EKF2_BARO_NOISE": 0.1,    # m
    "EKF2_GPS_CTRL": 5,        # GNSS horizontal position + velocity, not its height
    "EKF2_ACC_NOISE": 1.0,     # m/s^2 (EKF2's maximum)
    "EKF2_GYR_NOISE": 0.1,     # rad/s (EKF2's maximum)
}
SIH_PARAMS: dict[str, float | int] = {**COMPANION_PARAMS, **SIH_ESTIMATOR_PARAMS}


def is_build(path: Path) -> bool:
    return (path / "bin" / "px4").is_file() and (path / "etc").is_dir()


def find_build(explicit: str | os.PathLike | None = None) -> Path | None:
    """The PX4 build folder to use: ``explicit``, else ``$SNAMD_PX4``, else the default
    under ~/.cache/snamd/px4 (never a fall-back from one asked for); None unless it holds
    ``bin/px4`` and ``etc``."""
    asked = explicit or os.environ.get("SNAMD_PX4")
    path = Path(asked).expanduser() if asked else DEFAULT_BUILD
    return path if is_build(path) else None


def why_no_build(explicit: str | os.PathLike | None = None) -> str:
    """One line: why :func:`find_build` found nothing."""
    asked = explicit or os.environ.get("SNAMD_PX4")
    if asked:
        return f"no PX4 build at {asked} (needs bin/px4 and etc/)"
    return (f"no PX4 SITL build (set SNAMD_PX4, or build {DEFAULT_BUILD} with "
            "sim_bridge/px4/build_px4.sh)")


def params_script(params: Mapping[str, float | int]) -> str:
    """The ``px4-rc.params`` text that sets ``params`` (ints as ints, floats as floats)."""
    lines = ["#!/bin/sh", "# written by sim_bridge.px4.launcher"]
    for name, value in params.items():
        if not re.fullmatch(r"[A-Z0-9_]{1,16}", name):
            raise ValueError(f"not a PX4 parameter name: {name!r}")
        v = str(int(value)) if isinstance(value, int) else repr(float(value))
        lines.append(f"param set {name} {v}")
    return "\n".join(lines) + "\n"


def _px4_instance_busy(n: int) -> bool:
    """Some PX4 holds /tmp/px4_lock-N (PX4's own test: a write lock on it)."""
    path = f"/tmp/px4_lock-{n}"
    if not os.path.exists(path):
        return False
    try:
        fd = os.open(path, os.O_RDWR)
    except OSError:
        return True
    try:
        fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        fcntl.lockf(fd, fcntl.LOCK_UN)
        return False
    except OSError:
        return True
    finally:
        os.close(fd)


def claim_instance(instances=INSTANCES) -> tuple[int, int]:
    """(N, fd of our held lock) for the first free instance; RuntimeError if none."""
    for n in instances:
        fd = os.open(f"/tmp/snamd-px4-{n}.lock", os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            continue
        if _px4_instance_busy(n):
            os.close(fd)
            continue
        return n, fd
    raise RuntimeError(f"no free PX4 instance in {instances.start}..{instances.stop - 1}")


@dataclass
class Px4Sitl:
    """One PX4 SITL process; a context manager (``with Px4Sitl(build) as px4: ...``)."""

    build: Path
    airframe: int = 10040
    simulator: str | None = "sihsim"
    model: str | None = "sihsim_quadx"
    params: Mapping[str, float | int] = field(default_factory=lambda: dict(SIH_PARAMS))
    workdir: Path | None = None          # default: a fresh temporary folder, removed on stop
    keep_workdir: bool = False
    env: Mapping[str, str] = field(default_factory=dict)

    instance: int | None = None
    proc: subprocess.Popen | None = None
    log_lines: list[str] = field(default_factory=list)
    line_times_s: list[float] = field(default_factory=list)   # each line, s after launch

    def __post_init__(self) -> None:
        self.build = Path(self.build)
        self._lock_fd: int | None = None
        self._own_workdir = self.workdir is None
        self._cond = threading.Condition()
        self._reader: threading.Thread | None = None
        self.t_start: float | None = None

    # ---- the ports PX4 uses for instance N
    @property
    def companion_port(self) -> int:
        assert self.instance is not None
        return 14540 + self.instance

    @property
    def companion_url(self) -> str:
        return f"udpin://127.0.0.1:{self.companion_port}"

    @property
    def log_path(self) -> Path:
        assert self.workdir is not None
        return self.workdir / "px4.log"

    def start(self) -> Px4Sitl:
        bin_px4 = self.build / "bin" / "px4"
        etc = self.build / "etc"
        if not is_build(self.build):
            raise FileNotFoundError(why_no_build(self.build))
        self.instance, self._lock_fd = claim_instance()
        try:
            if self.workdir is None:
                self.workdir = Path(tempfile.mkdtemp(prefix=f"snamd-px4-{self.instance}-"))
            rootfs = self.workdir / "rootfs"
            hooks = self.workdir / "hooks"
            rootfs.mkdir(parents=True, exist_ok=True)
            hooks.mkdir(exist_ok=True)
            (hooks / "px4-rc.params").write_text(params_script(self.params))
            env = {k: v for k, v in os.environ.items() if not k.startswith("PX4_")}
            env.update({"PATH": f"{hooks}:{env.get('PATH', '/usr/bin:/bin')}",
                        "PX4_SYS_AUTOSTART": str(self.airframe)})
            if self.simulator:
                env["PX4_SIMULATOR"] = self.simulator
            if self.model:
                env["PX4_SIM_MODEL"] = self.model
            env.update(self.env)
            with contextlib.suppress(FileNotFoundError):
                os.unlink(f"/tmp/px4-sock-{self.instance}")   # a stale socket of ours
            log = open(self.log_path, "w", buffering=1)  # noqa: SIM115 - closed by the reader
            self.t_start = time.monotonic()
            self.proc = subprocess.Popen(
                [str(bin_px4), "-d", "-i", str(self.instance), "-w", str(rootfs), str(etc)],
                cwd=self.workdir, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT, start_new_session=True, preexec_fn=term_with_parent)
        except BaseException:
            self._release()
            raise
        self._reader = threading.Thread(target=self._read, args=(log,), daemon=True,
                                        name=f"px4-{self.instance}-log")
        self._reader.start()
        return self

    def _read(self, log) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        with log:
            for raw in self.proc.stdout:
                line = raw.decode("utf-8", "replace").rstrip("\n")
                log.write(line + "\n")
                t = time.monotonic() - (self.t_start or 0.0)
                with self._cond:
                    self.log_lines.append(line)
                    self.line_times_s.append(t)
                    self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()

    def first(self, text: str) -> float | None:
        """Seconds from launch to PX4's first log line containing ``text`` (None: not yet)."""
        with self._cond:
            for t, line in zip(self.line_times_s, self.log_lines, strict=True):
                if text in line:
                    return t
        return None

    def wait_for(self, text: str, timeout_s: float) -> float:
        """Seconds from launch to a log line containing ``text``; RuntimeError if PX4
        exits first or ``timeout_s`` passes (the last lines of its log in the message)."""
        assert self.proc is not None and self.t_start is not None
        t_end = time.monotonic() + timeout_s
        seen = 0
        with self._cond:
            while True:
                for t, line in zip(self.line_times_s[seen:], self.log_lines[seen:],
                                   strict=True):
                    if text in line:
                        return t
                seen = len(self.log_lines)
                left = t_end - time.monotonic()
                if self.proc.poll() is not None and not (self._reader and
                                                         self._reader.is_alive()):
                    raise RuntimeError(f"PX4 exited ({self.proc.returncode}) before "
                                       f"{text!r}: {self.tail()}")
                if left <= 0:
                    raise RuntimeError(f"no {text!r} from PX4 within {timeout_s:g} s: "
                                       f"{self.tail()}")
                self._cond.wait(min(left, 0.5))

    def command(self, module: str, *args: str, timeout_s: float = 20.0) -> tuple[int, str]:
        """One command to the running PX4's console (``bin/px4-<module> --instance N
        args``, as typed in its shell): (exit code, its output)."""
        assert self.instance is not None
        r = subprocess.run([str(self.build / "bin" / f"px4-{module}"), "--instance",
                            str(self.instance), *args], cwd=self.build / "bin",
                           capture_output=True, text=True, timeout=timeout_s, check=False)
        return r.returncode, (r.stdout + r.stderr).strip()

    def tail(self, n: int = 3) -> str:
        return " | ".join(line.strip() for line in self.log_lines[-n:])

    def stop(self, timeout_s: float = 10.0) -> int | None:
        """SIGTERM to PX4's process group, SIGKILL after ``timeout_s``; the working folder
        and the instance lock are released. Returns PX4's exit code (None if never run)."""
        rc = None
        p = self.proc
        if p is not None:
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGTERM)
                try:
                    p.wait(timeout_s)
                except subprocess.TimeoutExpired:
                    with contextlib.suppress(ProcessLookupError):
                        os.killpg(p.pid, signal.SIGKILL)
                    p.wait(5.0)
            # anything left in its group (px4 never forks, but be sure)
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(p.pid, signal.SIGKILL)
            rc = p.returncode
            if self._reader is not None:
                self._reader.join(timeout=2.0)
        self._release()
        return rc

    def _release(self) -> None:
        if self.instance is not None:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(f"/tmp/px4-sock-{self.instance}")
        if self._own_workdir and not self.keep_workdir and self.workdir is not None:
            shutil.rmtree(self.workdir, ignore_errors=True)
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None

    def __enter__(self) -> Px4Sitl:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
