"""The systemd unit, its sysusers file and the example daemon configs.

systemd's own tools judge the unit (``systemd-analyze verify`` and the offline security
review); a small parser checks the settings the daemon's safety story depends on.
"""

from __future__ import annotations

import fnmatch
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
UNIT = ROOT / "systemd" / "snamd.service"
SYSUSERS = ROOT / "systemd" / "snamd.sysusers"
INSTALLED_EXEC = "/opt/snamd/venv/bin/snamd"

ANALYZE = shutil.which("systemd-analyze")
needs_analyze = pytest.mark.skipif(
    ANALYZE is None, reason="systemd-analyze missing (Debian package systemd; .ci/bootstrap "
    "installs it)")


def parse_unit(text: str) -> dict[str, dict[str, list[str]]]:
    """systemd.syntax(7) enough for our unit: sections, repeated keys, comments, ``\\``
    continuations; an empty assignment resets a list, as systemd does."""
    sections: dict[str, dict[str, list[str]]] = {}
    current: dict[str, list[str]] | None = None
    pending = ""
    for raw in text.splitlines():
        line = raw.strip()
        if pending:
            line = pending + " " + line
            pending = ""
        if not line or line[0] in "#;":
            continue
        if line.endswith("\\"):
            pending = line[:-1].rstrip()
            continue
        if line.startswith("[") and line.endswith("]"):
            current = sections.setdefault(line[1:-1], {})
            continue
        assert current is not None, f"assignment outside a section: {line!r}"
        key, sep, value = line.partition("=")
        assert sep, f"not a KEY=VALUE line: {line!r}"
        key, value = key.strip(), value.strip()
        if value == "":
            current[key] = []
        else:
            current.setdefault(key, []).append(value)
    return sections


@pytest.fixture(scope="module")
def unit() -> dict[str, dict[str, list[str]]]:
    return parse_unit(UNIT.read_text())


def _one(unit: dict, section: str, key: str) -> str:
    values = unit[section].get(key, [])
    assert len(values) == 1, f"[{section}] {key}= set {len(values)} times: {values}"
    return values[0]


def _runnable_copy(tmp_path: Path) -> Path:
    """The unit with ExecStart's binary replaced by one that exists here (verify checks it)."""
    venv_snamd = Path(sys.executable).parent / "snamd"
    exe = venv_snamd if venv_snamd.exists() else Path(shutil.which("true") or "/bin/true")
    text = UNIT.read_text()
    assert f"ExecStart={INSTALLED_EXEC} " in text
    out = tmp_path / "snamd.service"
    out.write_text(text.replace(f"ExecStart={INSTALLED_EXEC} ", f"ExecStart={exe} "))
    return out


def _verify(path: Path) -> subprocess.CompletedProcess[str]:
    assert ANALYZE is not None
    return subprocess.run(
        [ANALYZE, "verify", "--recursive-errors=no", "--man=no", str(path)],
        capture_output=True, text=True, timeout=120, check=False)


def _complaints(res: subprocess.CompletedProcess[str], name: str) -> list[str]:
    return [ln for ln in (res.stdout + res.stderr).splitlines() if name in ln]


# ---------------------------------------------------------------------- systemd's verdict


@needs_analyze
def test_systemd_analyze_verify_accepts_the_unit(tmp_path: Path) -> None:
    res = _verify(_runnable_copy(tmp_path))
    assert res.returncode == 0, res.stdout + res.stderr
    assert _complaints(res, "snamd.service") == []


@needs_analyze
def test_verify_check_catches_a_broken_unit(tmp_path: Path) -> None:
    """Negative control: unknown keys and bad device rights are only *warnings* (exit 0), so
    the check above must read the output, and does."""
    bad = tmp_path / "snamd.service"
    bad.write_text(_runnable_copy(tmp_path).read_text()
                   .replace("WatchdogSec=2s", "WatchdogSecs=2s")
                   .replace("DeviceAllow=char-i2c rw", "DeviceAllow=char-i2c rx"))
    res = _verify(bad)
    complaints = _complaints(res, "snamd.service")
    assert any("WatchdogSecs" in c for c in complaints), res.stdout + res.stderr
    assert any("rx" in c for c in complaints), res.stdout + res.stderr


@needs_analyze
def test_verify_rejects_the_installed_path_when_missing(tmp_path: Path) -> None:
    """The shipped unit points at /opt/snamd/venv: verify fails loudly where it is absent."""
    if Path(INSTALLED_EXEC).exists():
        pytest.skip(f"{INSTALLED_EXEC} is installed on this machine")
    res = _verify(UNIT)
    assert res.returncode != 0
    assert any(INSTALLED_EXEC in c for c in _complaints(res, "snamd.service"))


@needs_analyze
def test_offline_security_review_sees_the_hardening(tmp_path: Path) -> None:
    assert ANALYZE is not None
    res = subprocess.run([ANALYZE, "security", "--offline=yes", str(_runnable_copy(tmp_path))],
                         capture_output=True, text=True, timeout=120, check=False)
    out = res.stdout + res.stderr
    score = [ln for ln in out.splitlines() if "Overall exposure level" in ln]
    assert score, out
    print(score[0])  # reported, not asserted (-s shows it)
    # systemd's own parser agrees these are in force (a ✓ line per setting).
    for setting in ("NoNewPrivileges=", "ProtectSystem=", "ProtectHome=", "PrivateTmp=",
                    "User=/DynamicUser=", "NotifyAccess=", "ProtectKernelTunables=",
                    "ProtectKernelModules=", "ProtectControlGroups=", "LockPersonality=",
                    "SystemCallArchitectures=", "RestrictRealtime="):
        assert any(ln.startswith("✓ " + setting) for ln in out.splitlines()), setting
    device_lines = [ln for ln in out.splitlines() if ln.startswith("✗ DeviceAllow=")]
    assert device_lines and "char-i2c:rw" in device_lines[0] and "char-ttyAMA:rw" in \
        device_lines[0], out


@pytest.mark.skipif(shutil.which("systemd-sysusers") is None, reason="systemd-sysusers missing")
def test_sysusers_file_creates_the_account(tmp_path: Path) -> None:
    root = tmp_path / "root"
    (root / "etc").mkdir(parents=True)
    res = subprocess.run(["systemd-sysusers", f"--root={root}", "--dry-run", str(SYSUSERS)],
                         capture_output=True, text=True, timeout=60, check=False)
    out = res.stdout + res.stderr
    assert res.returncode == 0, out
    assert "Creating user 'snamd'" in out
    for group in ("i2c", "dialout", "snamd"):
        assert f"Creating group '{group}'" in out, out
    assert not (root / "etc" / "passwd").exists()  # dry run


# ---------------------------------------------------------------------- what the daemon relies on


def test_unit_lifecycle_settings(unit: dict) -> None:
    svc = unit["Service"]
    assert _one(unit, "Service", "Type") == "notify"
    assert _one(unit, "Service", "NotifyAccess") == "main"
    assert _one(unit, "Service", "ExecStart") == \
        f"{INSTALLED_EXEC} run --config /etc/snamd/snamd.yaml"
    assert _one(unit, "Service", "WatchdogSec") == "2s"
    assert _one(unit, "Service", "TimeoutStartSec") == "120s"
    assert _one(unit, "Service", "TimeoutStopSec") == "15s"
    assert _one(unit, "Service", "KillSignal") == "SIGTERM"
    assert _one(unit, "Service", "Restart") == "on-failure"
    assert _one(unit, "Service", "RestartSec") == "2s"
    assert _one(unit, "Service", "RestartPreventExitStatus") == "2"  # snamd's config-error code
    assert "WatchdogSignal" not in svc  # SIGABRT: a stuck loop dumps its stack
    assert "network-online.target" in " ".join(unit["Unit"]["After"])
    assert "network-online.target" in " ".join(unit["Unit"]["Wants"])
    assert _one(unit, "Install", "WantedBy") == "multi-user.target"


def test_unit_identity_and_directories(unit: dict) -> None:
    assert _one(unit, "Service", "User") == "snamd"
    assert _one(unit, "Service", "Group") == "snamd"
    groups = " ".join(unit["Service"]["SupplementaryGroups"]).split()
    assert {"i2c", "dialout"} <= set(groups)
    assert _one(unit, "Service", "StateDirectory") == "snamd"
    assert _one(unit, "Service", "ConfigurationDirectory") == "snamd"


def test_unit_hardening_keeps_the_devices_reachable(unit: dict) -> None:
    svc = unit["Service"]
    for key, value in (("NoNewPrivileges", "yes"), ("ProtectSystem", "strict"),
                       ("ProtectHome", "yes"), ("PrivateTmp", "yes"),
                       ("DevicePolicy", "closed"), ("ProtectKernelTunables", "yes"),
                       ("ProtectKernelModules", "yes"), ("ProtectControlGroups", "yes"),
                       ("LockPersonality", "yes"), ("SystemCallArchitectures", "native")):
        assert _one(unit, "Service", key) == value, key
    # PrivateDevices would hide /dev/i2c-* and the serial ports; W^X would break ctypes
    # callbacks (MAVSDK); PrivateUsers would unmap the i2c/dialout groups.
    for absent in ("PrivateDevices", "MemoryDenyWriteExecute", "PrivateUsers"):
        assert absent not in svc, absent
    allowed = {tuple(v.split()) for v in svc["DeviceAllow"]}
    assert ("char-i2c", "rw") in allowed and ("/dev/i2c-1", "rw") in allowed
    serial = {"char-ttyAMA", "char-ttyS", "char-ttyUSB", "char-ttyACM"}
    assert serial <= {spec for spec, rights in allowed if rights == "rw"}
    families = " ".join(svc["RestrictAddressFamilies"]).split()
    assert set(families) == {"AF_UNIX", "AF_INET", "AF_INET6", "AF_NETLINK"}


def test_parser_handles_systemd_list_semantics() -> None:
    parsed = parse_unit("[Service]\n# c\nA=1\nA=2\nB=x \\\n  y\nA=\nA=3\n")
    assert parsed["Service"]["A"] == ["3"]
    assert parsed["Service"]["B"] == ["x y"]


# ---------------------------------------------------------------------- example configs


@pytest.mark.parametrize("name, mode", [("drone", "drone"), ("sim", "sim")])
def test_example_configs_load(name: str, mode: str) -> None:
    """The shipped examples pass the daemon's own validation and say what their name says."""
    daemon_config = pytest.importorskip("snamd.daemon_config")
    fc = daemon_config.load_daemon_config(ROOT / "configs" / f"{name}.yaml")
    d, arms = fc.daemon, fc.arms
    assert d.mode == mode
    assert d.state_dir == ""  # -> $STATE_DIRECTORY under systemd
    assert fc.snam.vehicle.arm_neutral_deg == (0.0, 0.0, 0.0, 0.0)
    lo, hi = d.geofence_min_enu_m, d.geofence_max_enu_m
    assert lo[2] < d.takeoff_alt_m < hi[2]  # the take-off height is inside the fence
    if mode == "drone":
        assert d.connection == "serial:///dev/ttyAMA0:921600"  # what the unit's DeviceAllow covers
        assert arms.source == "bno055"
        assert arms.mux_address == 0x70 and arms.sensor_addresses == (0x28,) * 4
        assert arms.read_rate_hz <= 25  # four arms on a 10 kHz bus
        assert d.time_scale == 1.0
    else:
        assert d.connection.startswith("udpin://127.0.0.1:")  # loopback only
        assert arms.source == "udp"


# ---------------------------------------------------------------------- Dockerfile


def _dockerfile_instructions() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) with comments dropped and ``\\`` continuations joined."""
    out: list[tuple[str, str]] = []
    pending = ""
    for raw in (ROOT / "Dockerfile").read_text().splitlines():
        line = raw.strip()
        if not pending and (not line or line.startswith("#")):
            continue
        if line.endswith("\\"):
            pending += line[:-1] + " "
            continue
        line = pending + line
        pending = ""
        word, _, rest = line.partition(" ")
        out.append((word.upper(), rest.strip()))
    assert not pending, "Dockerfile ends inside a continuation"
    return out


def test_dockerfile_runs_the_demo_as_snamd() -> None:
    ins = _dockerfile_instructions()
    # the base is a build argument (a stand-in where python:3.11-slim cannot be pulled)
    assert ins[:2] == [("ARG", "BASE=python:3.11-slim"), ("FROM", "${BASE}")]
    assert ("ENTRYPOINT", '["tini", "--"]') in ins      # PID 1 that forwards SIGTERM
    cmds = [a for i, a in ins if i == "CMD"]
    assert len(cmds) == 1
    assert json.loads(cmds[0]) == ["snamd", "demo", "--world", "box", "--out", "/data/box"]
    users = [a for i, a in ins if i == "USER"]
    assert users == ["snamd"]
    assert ("VOLUME", '["/data"]') in ins
    assert not any(i == "RUN" and "libusb-1.0-0" in a for i, a in ins)   # Open3D's, not ours
    assert any(i == "RUN" and "pip install" in a and "-c constraints.txt" in a and "sim" in a
               and "viz" in a for i, a in ins)
    ignored = [ln.strip() for ln in (ROOT / ".dockerignore").read_text().splitlines()
               if ln.strip() and not ln.startswith("#")]
    for i, args in ins:
        if i != "COPY":
            continue
        *sources, _dest = args.split()
        for src in sources:
            assert (ROOT / src).exists(), f"COPY {src}: not in the checkout"
            assert not any(fnmatch.fnmatch(src, pat) for pat in ignored), \
                f"COPY {src}: excluded by .dockerignore"
