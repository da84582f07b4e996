"""The drone install on Debian bookworm arm64, under emulation (issue 16).

A Debian bookworm arm64 root filesystem (``debootstrap --variant=minbase``, plus systemd,
which the service needs anyway) runs on this x86_64 machine through qemu-user-static and
binfmt_misc. In it, ``docs/pi-install.sh`` -- the very script docs/raspberry-pi.md tells the
user to run -- installs snamd from the lock file, offline, from aarch64 wheels that the same
script fetched on this machine (``--fetch-wheels``). Then the installed daemon is run the way
the drone runs it.

Cached under ~/.cache/snamd/arm64 (or $SNAMD_ARM64_CACHE): the base root filesystem (built
once), the wheelhouse (per lock), the installed root filesystem (per lock + source). Skips
with one line where the emulation cannot be had; ``.ci/install-arm64-emulation`` sets it up.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import platform
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

pytestmark = pytest.mark.arm64

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = "docs/pi-install.sh"
CACHE = Path(os.environ.get("SNAMD_ARM64_CACHE", Path.home() / ".cache" / "snamd" / "arm64"))
MIRROR = "http://deb.debian.org/debian"
BASE = CACHE / "base-bookworm"
BASE_OK = ".snamd-base-ok"
VENV = "/opt/snamd/venv"
SNAMD = f"{VENV}/bin/snamd"
PY = f"{VENV}/bin/python"
ENV = {"PATH": "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin",
       "HOME": "/root", "LANG": "C.UTF-8", "PYTHONUNBUFFERED": "1"}
NATIVE = platform.machine() == "aarch64"
# what pip installs from the checkout, plus what the script copies: a change re-runs the script
INSTALLED = ("snamd/", "sim_bridge/", "configs/", "systemd/", "pyproject.toml", "README.md",
             "constraints.txt", SCRIPT)


def _why_no_emulation() -> str | None:
    if sys.platform != "linux" or os.geteuid() != 0:
        return "needs root on Linux (chroot, mount)"
    for tool in ("debootstrap", "chroot", "mount"):
        if shutil.which(tool) is None:
            return f"{tool} missing (bash .ci/install-arm64-emulation)"
    if NATIVE:
        return None
    if shutil.which("qemu-aarch64-static") is None:
        return "qemu-user-static missing (bash .ci/install-arm64-emulation)"
    reg = Path("/proc/sys/fs/binfmt_misc/qemu-aarch64")
    if not reg.exists():
        return "no binfmt_misc entry for aarch64 (bash .ci/install-arm64-emulation)"
    text = reg.read_text()
    if not text.startswith("enabled"):
        return "binfmt_misc entry qemu-aarch64 is disabled (update-binfmts --enable)"
    if not re.search(r"^flags:.*F", text, re.M):
        return "binfmt_misc entry qemu-aarch64 lacks the F flag (needed to chroot)"
    return None


_WHY = _why_no_emulation()
if _WHY:
    pytest.skip(f"arm64 emulation unavailable: {_WHY}", allow_module_level=True)


def _say(msg: str) -> None:
    print(f"[arm64] {msg}", file=sys.stderr, flush=True)


def _nice(argv: list[str]) -> list[str]:
    return ["nice", "-n", "10", *argv]


def _run_logged(argv: list[str], log: Path, what: str, timeout_s: float, **kw) -> None:
    t0 = time.monotonic()
    with log.open("w") as f:
        r = subprocess.run(argv, stdout=f, stderr=subprocess.STDOUT, timeout=timeout_s, **kw)
    tail = "\n".join(log.read_text(errors="replace").splitlines()[-25:])
    assert r.returncode == 0, f"{what} failed (exit {r.returncode}, log {log}):\n{tail}"
    _say(f"{what}: {time.monotonic() - t0:.0f} s")


def _base_rootfs() -> Path:
    if (BASE / BASE_OK).exists():
        return BASE
    CACHE.mkdir(parents=True, exist_ok=True)
    tmp = CACHE / "base.tmp"
    _rmtree_rootfs(tmp)
    cmd = ["debootstrap", "--arch=arm64", "--variant=minbase", "--include=systemd"]
    _run_logged(_nice([*cmd, "--foreign", "bookworm", str(tmp), MIRROR]),
                CACHE / "debootstrap-1.log", "debootstrap, first stage", 1800)
    _run_logged(_nice(["chroot", str(tmp), "/debootstrap/debootstrap", "--second-stage"]),
                CACHE / "debootstrap-2.log", "debootstrap, second stage (emulated)", 3600)
    (tmp / BASE_OK).write_text(" ".join(cmd) + " bookworm\n")
    tmp.rename(BASE)
    return BASE


def _source_files() -> list[str]:
    """The checkout as git sees it, untracked but not ignored files included."""
    out = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
                         cwd=ROOT, capture_output=True, check=True).stdout
    return sorted(p for p in out.decode().split("\0") if p and (ROOT / p).is_file())


def _digest(paths: list[str], extra: str = "") -> str:
    h = hashlib.sha256(extra.encode())
    for p in paths:
        h.update(p.encode() + b"\0" + (ROOT / p).read_bytes() + b"\0")
    return h.hexdigest()[:16]


def _replace_others(prefix: str, keep: Path) -> None:
    for old in CACHE.glob(prefix + "*"):
        if old != keep:
            _rmtree_rootfs(old)


def _wheelhouse() -> Path:
    """aarch64 wheels for the lock, fetched here the way the doc fetches them."""
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    deps = repr((meta["build-system"], meta["project"]["dependencies"]))
    dest = CACHE / f"wheels-{_digest(['constraints.txt', SCRIPT], deps)}"
    if dest.is_dir():
        return dest
    tmp = CACHE / "wheels.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    env = {**os.environ, "PIP": f"{sys.executable} -m pip"}
    _run_logged([str(ROOT / SCRIPT), "--fetch-wheels", str(tmp)],
                CACHE / "fetch-wheels.log", "pi-install.sh --fetch-wheels (native)", 900, env=env)
    tmp.rename(dest)
    _replace_others("wheels-", dest)
    return dest


def _mount_proc(root: Path) -> None:
    if not os.path.ismount(root / "proc"):
        subprocess.run(["mount", "-t", "proc", "proc", str(root / "proc")], check=True)


def _umount_proc(root: Path) -> None:
    if os.path.ismount(root / "proc"):
        subprocess.run(["umount", "-l", str(root / "proc")], check=False)


def _rmtree_rootfs(root: Path) -> None:
    """Delete a root filesystem, first unmounting whatever a killed run left mounted in it
    (our /proc, debootstrap's /proc and /sys): never recurse into the host's."""
    prefix = str(root.resolve()) + "/"
    with open("/proc/mounts") as f:
        mounts = [m.split()[1] for m in f if m.split()[1].startswith(prefix)]
    for m in sorted(mounts, reverse=True):
        subprocess.run(["umount", "-l", m], check=False)
    shutil.rmtree(root, ignore_errors=True)


def _pi_install(root: Path, what: str) -> None:
    _mount_proc(root)
    try:
        _run_logged(_nice(chroot_argv(root, f"/opt/snamd/src/{SCRIPT}",   # as the doc runs it
                                      "--wheelhouse", "/root/wheels")),
                    CACHE / "install.log", what, 3600)
    finally:
        _umount_proc(root)


def _installed_rootfs() -> Path:
    """The base with snamd installed by docs/pi-install.sh --wheelhouse, as the doc says.

    A new install script or lock starts again from the base (the fresh install); any other
    change to what is installed only re-runs the script over the previous install, which is
    the doc's update path (`git pull`, run it again)."""
    base = _base_rootfs()
    wheels = _wheelhouse()
    files = _source_files()
    src_key = _digest([p for p in files if p.startswith(INSTALLED)])
    dest = CACHE / f"installed-{_digest([SCRIPT, 'constraints.txt'])}"
    stamp = dest / ".snamd-installed"        # the source digest the install is of
    if stamp.exists() and stamp.read_text().split() == [src_key, wheels.name]:
        _say(f"cached install {dest.name}")
        return dest
    pending = dest / ".snamd-fresh-install-pending"   # a fresh install that did not finish
    if pending.exists():
        _rmtree_rootfs(dest)
    fresh = not dest.exists()
    if fresh:
        tmp = CACHE / "installed.tmp"
        _rmtree_rootfs(tmp)
        subprocess.run(["cp", "-a", "--reflink=auto", str(base), str(tmp)], check=True)
        shutil.copy(Path("/etc/resolv.conf").resolve(), tmp / "etc" / "resolv.conf")  # apt
        (tmp / pending.name).touch()
        tmp.rename(dest)
        _replace_others("installed-", dest)
    stamp.unlink(missing_ok=True)
    src = dest / "opt" / "snamd" / "src"
    shutil.rmtree(src, ignore_errors=True)   # as a fresh checkout: no build/ or egg-info
    for p in files:
        (src / p).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / p, src / p)
    shutil.rmtree(dest / "root" / "wheels", ignore_errors=True)
    subprocess.run(["cp", "-al", str(wheels), str(dest / "root" / "wheels")], check=True)
    _pi_install(dest, "pi-install.sh --wheelhouse (emulated, "
                + ("fresh install)" if fresh else "update over the cached install)"))
    pending.unlink(missing_ok=True)
    stamp.write_text(f"{src_key} {wheels.name}\n")
    return dest


@pytest.fixture(scope="module")
def rootfs():
    root = _installed_rootfs()
    _mount_proc(root)
    yield root
    _umount_proc(root)


def chroot_argv(root: Path, *argv: str, env: dict[str, str] | None = None) -> list[str]:
    e = {**ENV, **(env or {})}
    return ["chroot", str(root), "env", "-i", *(f"{k}={v}" for k, v in e.items()), *argv]


def chroot_run(root: Path, *argv: str, timeout_s: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(chroot_argv(root, *argv), capture_output=True, text=True,
                          timeout=timeout_s)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("0.0.0.0", 0))
        return s.getsockname()[1]


def udp_bound_by(pid: int, port: int) -> bool:
    """True when process ``pid`` holds a UDP socket bound to ``port`` (/proc/net/udp*, the
    socket inode matched against the process's file descriptors)."""
    inodes = set()
    for table in ("/proc/net/udp", "/proc/net/udp6"):
        with open(table) as f:
            for line in f.readlines()[1:]:
                cols = line.split()
                if int(cols[1].rsplit(":", 1)[1], 16) == port:
                    inodes.add(cols[9])
    try:
        fds = os.listdir(f"/proc/{pid}/fd")
    except FileNotFoundError:
        return False
    for fd in fds:
        with contextlib.suppress(OSError):
            if os.readlink(f"/proc/{pid}/fd/{fd}") in {f"socket:[{i}]" for i in inodes}:
                return True
    return False


class Daemon:
    """``snamd run`` inside the root filesystem, its stderr collected by a thread."""

    def __init__(self, root: Path, config: str):
        import threading
        self.proc = subprocess.Popen(
            chroot_argv(root, SNAMD, "run", "--config", config, "--log-level", "info",
                        env={"STATE_DIRECTORY": "/tmp/snamd-state"}),
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        self.lines: list[str] = []
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self) -> None:
        for line in self.proc.stderr:
            self.lines.append(line.rstrip("\n"))

    def wait_for(self, pred, timeout_s: float, what: str):
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            got = pred()
            if got:
                return got
            assert self.proc.poll() is None, (
                f"snamd run exited ({self.proc.returncode}) before {what}:\n" + self.log())
            time.sleep(0.1)
        raise AssertionError(f"no {what} within {timeout_s:g} s:\n" + self.log())

    def sigterm(self, timeout_s: float) -> tuple[int | None, float]:
        t0 = time.monotonic()
        self.proc.send_signal(signal.SIGTERM)
        try:
            rc = self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            rc = None
            self.proc.kill()
            self.proc.wait(30)
        self._t.join(5)
        return rc, time.monotonic() - t0

    def log(self) -> str:
        return "\n".join(self.lines[-30:])

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(30)


# ----------------------------------------------------------------------------- the install

def test_it_is_arm64_and_the_lock_holds(rootfs):
    r = chroot_run(rootfs, PY, "-c", "import platform, sys; "
                   "print(platform.machine(), sys.version.split()[0])")
    assert r.returncode == 0, r.stderr
    machine, pyver = r.stdout.split()
    assert machine == "aarch64"
    assert pyver.startswith("3.11."), pyver            # bookworm's Python, as on the Pi
    lock = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        if "==" in line and not line.startswith("#"):
            name, ver = line.split("==")
            lock[re.sub(r"[-_.]+", "-", name).lower()] = ver.strip()
    r = chroot_run(rootfs, PY, "-m", "pip", "list", "--format=freeze",
                   "--disable-pip-version-check")
    assert r.returncode == 0, r.stderr
    installed = {re.sub(r"[-_.]+", "-", n).lower(): v for n, v in
                 (line.split("==") for line in r.stdout.split())}
    unlocked = {n for n in installed if n not in lock} - {"snamd", "pip", "setuptools"}
    assert not unlocked, f"installed but not in constraints.txt: {sorted(unlocked)}"
    off = {n: (v, lock[n]) for n, v in installed.items() if n in lock and lock[n] != v}
    assert not off, f"installed != lock: {off}"
    # what the doc says the drone gets: filterpy pulls matplotlib and scipy; no Open3D
    for name in ("mavsdk", "numpy", "filterpy", "scipy", "matplotlib", "mcap", "smbus2"):
        assert name in installed, name
    assert "open3d" not in installed and "mujoco" not in installed


def test_service_account_and_config(rootfs):
    r = chroot_run(rootfs, "id", "-nG", "snamd")
    assert r.returncode == 0, r.stderr
    assert {"i2c", "dialout"} <= set(r.stdout.split()), r.stdout
    r = chroot_run(rootfs, "getent", "passwd", "snamd")
    assert r.stdout.strip().endswith(":/var/lib/snamd:/usr/sbin/nologin"), r.stdout
    assert (rootfs / "etc/snamd/snamd.yaml").read_text() == \
        (ROOT / "configs/drone.yaml").read_text()


def test_snamd_help(rootfs):
    r = chroot_run(rootfs, SNAMD, "--help")
    assert r.returncode == 0, r.stderr
    for cmd in ("run", "calibrate-arms", "replay"):
        assert cmd in r.stdout


def test_every_snamd_module_and_the_drone_dependencies_import(rootfs):
    code = ("import importlib, pkgutil, snamd\n"
            "mods = sorted(m.name for m in pkgutil.iter_modules(snamd.__path__))\n"
            "for m in mods: importlib.import_module('snamd.' + m)\n"
            "import filterpy.kalman, scipy.linalg, matplotlib.pyplot, mcap.writer, smbus2\n"
            "import yaml, numpy, mavsdk.asyncio\n"
            "print(len(mods))\n")
    r = chroot_run(rootfs, PY, "-c", code)
    assert r.returncode == 0, r.stderr
    assert int(r.stdout) >= 20


def test_mavsdk_native_library_loads_and_binds_udp(rootfs):
    port = free_udp_port()
    code = ("import asyncio, sys\n"
            "from mavsdk.asyncio import ComponentType, Configuration, Mavsdk\n"
            "async def main():\n"
            "    m = Mavsdk(Configuration.create_with_component_type("
            "ComponentType.COMPANION_COMPUTER))\n"
            f"    await m.add_any_connection('udpin://0.0.0.0:{port}')\n"
            "    print('connected', flush=True)\n"
            "    await asyncio.get_running_loop().run_in_executor(None, sys.stdin.read)\n"
            "asyncio.run(main())\n")
    p = subprocess.Popen(chroot_argv(rootfs, PY, "-c", code), stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = p.stdout.readline()
        assert line.strip() == "connected", p.stderr.read() if p.poll() is not None else line
        t_end = time.monotonic() + 10
        while not udp_bound_by(p.pid, port) and time.monotonic() < t_end:
            time.sleep(0.1)
        assert udp_bound_by(p.pid, port), f"MAVSDK did not bind UDP port {port}"
    finally:
        p.stdin.close()
        try:
            p.wait(30)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


# ----------------------------------------------------------------------------- snamd run

RETRY = re.compile(r"ERROR\s+snamd\.daemon: cannot open MAVLink connection "
                   r"'serial:///dev/ttyAMA0:921600': .*; retrying$")


def _stopped_cleanly(d: Daemon, rc: int, took_s: float, phase: str) -> None:
    """As documented: SIGTERM ends the daemon with exit 0 within 2 s, no traceback."""
    assert not any("Traceback" in x for x in d.lines), d.log()
    assert rc == 0, f"exit {rc} after SIGTERM:\n{d.log()}"
    assert took_s <= 2.0, f"{phase}: SIGTERM took {took_s:.1f} s:\n{d.log()}"
    _say(f"{phase}: SIGTERM -> exit 0 in {took_s:.2f} s (emulated)")


def test_run_without_the_serial_port_retries_with_one_line_then_stops_on_sigterm(rootfs):
    """The shipped config on a machine without /dev/ttyAMA0: a one-line error, retried every
    2 s (docs: the unit's start waits for PX4); SIGTERM while retrying -> exit 0 within 2 s."""
    assert not (rootfs / "dev/ttyAMA0").exists()
    d = Daemon(rootfs, "/etc/snamd/snamd.yaml")
    try:
        d.wait_for(lambda: sum(bool(RETRY.search(x)) for x in d.lines) >= 2, 120,
                   "two retried connection errors")
        stamps = [time.mktime(time.strptime(x[:19], "%Y-%m-%d %H:%M:%S"))
                  for x in d.lines if RETRY.search(x)]
        assert 1 <= stamps[1] - stamps[0] <= 6, d.log()    # retried after ~2 s, not spinning
        rc, took_s = d.sigterm(15)
    finally:
        d.kill()
    _stopped_cleanly(d, rc, took_s, "serial missing")


def test_run_waiting_for_px4_on_udp_binds_and_stops_on_sigterm(rootfs):
    """Over UDP with no PX4: the daemon's MAVSDK binds the port and waits for the autopilot;
    SIGTERM in that wait -> exit 0 within 2 s (issue 16 item 2; the unit's stop timeout)."""
    port = free_udp_port()
    text = (rootfs / "etc/snamd/snamd.yaml").read_text()
    text, n = re.subn(r"(?m)^  connection: .*$", f"  connection: udpin://0.0.0.0:{port}", text)
    assert n == 1
    (rootfs / "tmp/snamd-udp.yaml").write_text(text)
    d = Daemon(rootfs, "/tmp/snamd-udp.yaml")
    try:
        d.wait_for(lambda: udp_bound_by(d.proc.pid, port), 120, f"UDP port {port} bound")
        time.sleep(1.0)                                    # inside the wait for PX4
        rc, took_s = d.sigterm(40)
    finally:
        d.kill()
    _stopped_cleanly(d, rc, took_s, "udp wait")
