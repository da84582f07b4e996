"""Typed, validated configuration for snamd.

YAML goes in, frozen dataclasses come out. Every numeric field declares its allowed range
in its metadata; an unknown key, a wrong type or an out-of-range value raises
:class:`ConfigError` whose message is one line naming the dotted key and what is allowed.

Two profiles share one schema:

* ``thesis`` - the 2023 thesis as written (the odometry-residual wrench with the 50-sample
  moving average, a = 0.1 low-pass on the yaw rate, the lab's contact admittance with
  position setpoints only, setpoints d_step ahead, yaw-rate-triggered turning, mapping above
  1.51 N with the ``BlockMapper``, no Recover state and no loop closure).
* ``snamd`` (default) - our improvements: a Kalman-fused wrench (odometry residual + arm
  springs) with no moving-average lag, contact hysteresis, force feed-forward, edge pivots,
  the ``ContactMapper``, Recover and loop closure.

A user file only states what differs from its profile: ``load_config`` starts from the
profile's defaults and overlays the file.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from .config_schema import (  # noqa: F401 - the schema's names, re-exported
    ConfigError,
    ControlConfig,
    FilterConfig,
    MappingConfig,
    MissionConfig,
    SnamConfig,
    ThresholdsConfig,
    VehicleConfig,
    WrenchConfig,
    _build,
    _check_consistency,
    _merge,
    build_dataclass,
    choice,
    config_to_dict,
    num,
    seq,
)

# --------------------------------------------------------------------------- profiles

PROFILE_DIR = Path(__file__).resolve().parent / "profiles"


def _profile_overlay(name: str) -> dict[str, Any]:
    """A bundled profile's overlay on the schema defaults (snamd/profiles/NAME.yaml)."""
    data = yaml.safe_load((PROFILE_DIR / f"{name}.yaml").read_text())
    if not isinstance(data, dict):  # pragma: no cover - a packaging error
        raise ConfigError(f"profiles/{name}.yaml: expected a mapping at the top level")
    return data


# snamd is the schema's defaults; the thesis overlay lives in snamd/profiles/thesis.yaml
PROFILES: dict[str, dict[str, Any]] = {
    "snamd": {},
    "thesis": _profile_overlay("thesis"),
}



def config_from_dict(data: dict[str, Any] | None, profile: str | None = None) -> SnamConfig:
    """Build a validated config: profile defaults overlaid with ``data``.

    ``profile`` (e.g. from the command line) wins over ``data['profile']``.
    """
    data = dict(data or {})
    if not isinstance(data, dict):  # pragma: no cover - guarded by caller
        raise ConfigError("config: expected a mapping at the top level")
    name = profile or data.get("profile", "snamd")
    if name not in PROFILES:
        raise ConfigError(f"profile: {name!r} is not one of {', '.join(PROFILES)}")
    merged = _merge(PROFILES[name], data)
    merged["profile"] = name
    cfg = _build(SnamConfig, merged)
    _check_consistency(cfg)
    return cfg


def read_yaml(path: str | Path, what: str = "config",
              error: type[ValueError] = ConfigError) -> Any:
    """Parse a YAML file; an unreadable file or bad YAML is one line naming file and line."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise error(f"{p}: cannot read {what} ({e.strerror or e})") from None
    except UnicodeDecodeError as e:
        raise error(f"{p}: is not a text file (byte {e.start} is not UTF-8)") from None
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" line {mark.line + 1}" if mark else ""
        raise error(f"{p}:{where} is not valid YAML") from None


def read_config_mapping(path: str | Path) -> dict[str, Any]:
    """A YAML config file as a mapping (an empty file is {}); one-line errors otherwise."""
    data = read_yaml(path)
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    return data


def load_config(path: str | Path | None, profile: str | None = None) -> SnamConfig:
    """Load a YAML file (or just the profile when ``path`` is None)."""
    if path is None:
        return config_from_dict({}, profile)
    data = read_config_mapping(path)
    try:
        return config_from_dict(data, profile)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None
