"""Configuration: Table 1 defaults, the two profiles, YAML overlay and one-line errors."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest

from snamd.config import (
    PROFILES,
    ConfigError,
    SnamConfig,
    VehicleConfig,
    config_from_dict,
    config_to_dict,
    load_config,
)
from snamd.vehicle import VehicleGeometry

# --------------------------------------------------------------------------- defaults


def test_thresholds_default_to_table_1_of_the_thesis():
    """The thesis profile runs Table 1 exactly."""
    th = config_from_dict({}, "thesis").thresholds
    assert th.yaw_rate_turn_rad_s == 0.4     # psi_dot_0
    assert th.turn_rate_rad_s == 0.26        # psi_dot_c
    assert th.f_contact_n == 1.5             # delta_0 / f_0
    assert th.f_turn_contact_n == 1.6        # delta_psi0
    assert th.d_step_m == 0.25               # frontier distance
    assert th.f_des_n == 1.25                # force held on the wall
    assert th.f_map_n == 1.51                # delta_map, just above f_0
    # the thesis' ordering: f_des < f_0 < f_map < f_psi0
    assert th.f_des_n < th.f_contact_n < th.f_map_n < th.f_turn_contact_n


def test_snamd_maps_a_contact_held_at_f_des():
    """snamd's one departure from Table 1: f_map = 0.5 N. Table 1's 1.51 N lies above the
    1.25 N held in contact, so a steady contact at f_des would never start mapping (the
    thesis only maps on force overshoots). 0.5 N is below f_des and above the release
    threshold and the mapping-stop level, so a contact held, even lightly while the push
    builds up on a new wall, maps; each guard maps only above its own force gate."""
    th = config_from_dict({}, "snamd").thresholds
    assert th.f_map_n == 0.5
    assert config_from_dict({}).thresholds.f_map_n == 0.5        # the default profile
    assert th.f_map_stop_n < th.f_release_n < th.f_map_n < th.f_des_n < th.f_contact_n


def test_table_1_is_shared_by_both_profiles():
    a = config_from_dict({}, "snamd").thresholds
    b = config_from_dict({}, "thesis").thresholds
    for name in ("yaw_rate_turn_rad_s", "turn_rate_rad_s", "f_contact_n", "f_turn_contact_n",
                 "d_step_m", "f_des_n"):
        assert getattr(a, name) == getattr(b, name), name
    # delta_map is Table 1's in the thesis profile only (see the test above)
    assert (a.f_map_n, b.f_map_n) == (0.5, 1.51)


def test_vehicle_defaults_are_xplorer():
    v = config_from_dict({}).vehicle
    assert v == VehicleConfig()
    assert v.mass_kg == 1.2
    assert v.arm_azimuth_deg == (45.0, 135.0, 225.0, 315.0)    # X configuration
    assert v.arm_hinge_radius_m == 0.034
    assert v.arm_lever_m == 0.15
    assert v.guard_radius_m == 0.085
    assert v.arm_stiffness_nm_rad == 1.3077
    assert v.arm_range_deg == 30.0
    assert v.arm_neutral_deg == (0.0, 0.0, 0.0, 0.0)
    assert v.bbox_half_m == 0.21                                # thesis section 3.2.3
    assert v.has_arm_sensors is True
    # thesis section 3.1: 43 cm edge to edge, i.e. 0.215 m from the CG to a guard rim
    half = VehicleGeometry(v).half_extent_m()
    assert half == pytest.approx(0.215, abs=1e-3)
    assert half == pytest.approx((0.034 + 0.15) * math.cos(math.radians(45)) + 0.085,
                                 rel=1e-12)


def test_eq_3_4_and_3_6_filter_defaults():
    f = config_from_dict({}, "thesis").filters
    assert f.moving_average_n == 50 and isinstance(f.moving_average_n, int)
    assert f.yaw_rate_lowpass_a == 0.1


def test_config_is_frozen():
    cfg = config_from_dict({})
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.thresholds.f_contact_n = 3.0  # type: ignore[misc]


# --------------------------------------------------------------------------- profiles


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}.{k}" if prefix else k
        if isinstance(v, dict):
            out.update(_flat(v, key))
        else:
            out[key] = v
    return out


def test_both_profiles_load_and_differ_exactly_where_documented():
    s = config_from_dict({}, "snamd")
    t = config_from_dict({}, "thesis")
    assert s.profile == "snamd" and t.profile == "thesis"
    assert config_from_dict({}).profile == "snamd"              # the default
    # thesis as written
    assert t.filters.wrench_filter == "moving_average"
    assert t.wrench.source == "odometry"
    assert t.mapping.mapper == "block"
    assert t.mission.recover_enabled is False
    # the thesis' "terminated upon reaching back to the initial point of contact" (it
    # stopped by hand after one loop): the same loop-closure test as snamd
    assert t.mission.loop_closure_enabled is True
    assert t.mapping.rate_hz == 30.0                            # the thesis' mapping node
    assert t.control.advance == "frontier"
    assert t.control.turning_mode == "hold"
    # the lab's interaction controller (eq 3.9), no force feed-forward
    assert (t.control.contact_adm_m, t.control.contact_adm_d, t.control.contact_adm_k) \
        == (1.0, 24.5, 24.5)
    assert t.control.force_feedforward is False
    assert t.control.follow_curves is False
    # the thesis never tests for a lost contact (Algorithm 3 leaves Traversal only on a
    # yaw-rate spike), so f_release is not the thesis' to set: the profile leaves it alone
    assert "f_release_n" not in PROFILES["thesis"]["thresholds"]
    assert t.thresholds.f_release_n == s.thresholds.f_release_n
    # ours
    assert s.filters.wrench_filter == "none"
    assert s.wrench.source == "fused"
    assert s.mapping.mapper == "contact"
    assert s.mission.recover_enabled is True
    assert s.mission.loop_closure_enabled is True
    assert s.control.advance == "carrot"
    assert s.control.turning_mode == "round"
    assert s.thresholds.f_release_n < s.thresholds.f_des_n < s.thresholds.f_contact_n
    # a soft contact spring whose offset grows to what PX4's ~2 N/m position loop needs,
    # with f_des applied directly as an acceleration feed-forward
    assert (s.control.contact_adm_m, s.control.contact_adm_d, s.control.contact_adm_k,
            s.control.contact_adm_max_m) == (0.5, 3.0, 2.0, 0.25)
    assert s.control.force_feedforward is True
    assert s.control.follow_curves is False       # opt-in (config_schema.py: why)
    assert s.thresholds.turn_min_deg == 40.0
    assert s.thresholds.turn_min_deg < s.thresholds.turn_max_deg
    # the thesis' documented differences are all there, and everything that differs is
    # stated in the thesis profile's overlay (no hidden coupling)
    fs, ft = _flat(config_to_dict(s)), _flat(config_to_dict(t))
    differ = {k for k in fs if fs[k] != ft[k]}
    assert differ >= {
        "profile", "filters.wrench_filter", "wrench.source", "mapping.mapper",
        "mission.recover_enabled", "control.advance",
        "control.turning_mode", "thresholds.f_map_n", "control.contact_adm_m",
        "control.contact_adm_d", "control.contact_adm_k", "control.force_feedforward",
    }
    assert "thresholds.f_release_n" not in differ
    overlay = set(_flat(PROFILES["thesis"]))
    assert differ - {"profile"} <= overlay
    assert all(ft[k] == v for k, v in _flat(PROFILES["thesis"]).items())


def test_thesis_overlay_is_the_bundled_profile_file():
    """The thesis profile is snamd/profiles/thesis.yaml, shipped as package data."""
    import yaml

    from snamd import config

    path = config.PROFILE_DIR / "thesis.yaml"
    assert yaml.safe_load(path.read_text()) == PROFILES["thesis"]
    assert PROFILES["snamd"] == {}


def test_profile_argument_wins_over_the_data():
    cfg = config_from_dict({"profile": "thesis"}, "snamd")
    assert cfg.profile == "snamd" and cfg.mapping.mapper == "contact"
    assert config_from_dict({"profile": "thesis"}).mapping.mapper == "block"


def test_load_config_none_gives_the_profile():
    assert load_config(None) == config_from_dict({})
    assert load_config(None, "thesis") == config_from_dict({}, "thesis")


# --------------------------------------------------------------------------- YAML overlay


def test_yaml_file_overlays_its_profile(tmp_path: Path):
    p = tmp_path / "lab.yaml"
    p.write_text(
        "profile: thesis\n"
        "thresholds:\n"
        "  f_des_n: 1.0\n"
        "mapping:\n"
        "  grid_m: 0.02\n"
        "vehicle:\n"
        "  arm_neutral_deg: [1.5, -2, 0, 0.25]\n"
    )
    cfg = load_config(p)
    assert isinstance(cfg, SnamConfig)
    assert cfg.profile == "thesis"
    assert cfg.thresholds.f_des_n == 1.0                    # from the file
    assert cfg.thresholds.f_map_n == 1.51                   # thesis, same section: kept
    assert cfg.thresholds.f_release_n == 0.4                # not the thesis': the default
    assert cfg.thresholds.f_contact_n == 1.5                # default, same section: kept
    assert cfg.mapping.grid_m == 0.02
    assert cfg.mapping.mapper == "block"                    # thesis, same section: kept
    assert cfg.filters.wrench_filter == "moving_average"    # thesis, other section
    assert cfg.vehicle.arm_neutral_deg == (1.5, -2.0, 0.0, 0.25)
    assert all(isinstance(a, float) for a in cfg.vehicle.arm_neutral_deg)
    # the command line's profile wins over the file's, the file's values still apply
    cfg2 = load_config(p, "snamd")
    assert cfg2.profile == "snamd"
    assert cfg2.thresholds.f_des_n == 1.0
    assert cfg2.thresholds.f_release_n == 0.4
    assert cfg2.thresholds.f_map_n == 0.5                   # snamd's, not the thesis'
    assert cfg2.mapping.mapper == "contact"


def test_empty_yaml_file_is_the_default_profile(tmp_path: Path):
    p = tmp_path / "empty.yaml"
    p.write_text("# nothing\n")
    assert load_config(p) == config_from_dict({})


# --------------------------------------------------------------------------- errors


def _one_line(e: pytest.ExceptionInfo) -> str:
    msg = str(e.value)
    assert isinstance(e.value, ValueError)
    assert "\n" not in msg, msg
    assert msg.strip() == msg and msg
    return msg


ERRORS = [
    # (data, the dotted key the message starts with, what must be named as allowed)
    ({"bogus": 1}, "bogus", "allowed: profile, vehicle, thresholds"),
    ({"wrench": {"bogus": 1}}, "wrench.bogus", "allowed: source, residual, gravity_m_s2"),
    ({"vehicle": {"arm_stiffnes_nm_rad": 1.0}}, "vehicle.arm_stiffnes_nm_rad",
     "arm_stiffness_nm_rad"),
    ({"thresholds": {"f_contact_n": 100}}, "thresholds.f_contact_n", "[0.05, 50]"),
    ({"thresholds": {"f_des_n": -1}}, "thresholds.f_des_n", "[0, 50]"),
    ({"filters": {"moving_average_n": 0}}, "filters.moving_average_n", "[1, 1000]"),
    ({"thresholds": {"f_contact_n": "1.5"}}, "thresholds.f_contact_n", "number"),
    ({"thresholds": {"f_contact_n": True}}, "thresholds.f_contact_n", "number"),
    ({"filters": {"moving_average_n": True}}, "filters.moving_average_n", "number"),
    ({"filters": {"moving_average_n": 2.5}}, "filters.moving_average_n", "whole number"),
    ({"vehicle": {"has_arm_sensors": 1}}, "vehicle.has_arm_sensors", "true or false"),
    ({"vehicle": {"arm_azimuth_deg": [45, 135, 225]}}, "vehicle.arm_azimuth_deg",
     "list of 4"),
    ({"vehicle": {"arm_azimuth_deg": [45, 135, 225, 315, 0]}}, "vehicle.arm_azimuth_deg",
     "list of 4"),
    ({"vehicle": {"arm_azimuth_deg": "abc"}}, "vehicle.arm_azimuth_deg", "list of 4"),
    ({"vehicle": {"arm_azimuth_deg": [True, 135, 225, 315]}}, "vehicle.arm_azimuth_deg[0]",
     "number"),
    ({"vehicle": {"arm_azimuth_deg": [45, 135, 400, 315]}}, "vehicle.arm_azimuth_deg[2]",
     "[0, 360]"),
    ({"thresholds": {"f_contact_n": math.inf}}, "thresholds.f_contact_n", "finite"),
    ({"thresholds": {"f_contact_n": -math.inf}}, "thresholds.f_contact_n", "finite"),
    ({"thresholds": {"f_contact_n": math.nan}}, "thresholds.f_contact_n", "finite"),
    ({"vehicle": {"arm_neutral_deg": [math.nan, 0, 0, 0]}}, "vehicle.arm_neutral_deg[0]",
     "[-30, 30]"),
    ({"wrench": {"source": "magic"}}, "wrench.source", "fused, odometry, arms"),
    ({"mission": {"give_up_action": "land"}}, "mission.give_up_action", "return, hold"),
    ({"mission": {"search_radius_m": 0.0}}, "mission.search_radius_m", "[0.2, 1000]"),
    ({"mapping": {"mapper": 3}}, "mapping.mapper", "string"),
    ({"thresholds": 5}, "thresholds", "mapping"),
    ({"profile": "lab"}, "profile", "snamd, thesis"),
    ({"thresholds": {"f_release_n": 2.0}}, "thresholds.f_release_n",
     "thresholds.f_contact_n (1.5)"),
    ({"vehicle": {"arm_range_deg": 10, "arm_neutral_deg": [0, 12, 0, 0]}},
     "vehicle.arm_neutral_deg[1]", "[-10, 10] (vehicle.arm_range_deg)"),
    ({"live": {"port": 70000}}, "live.port", "[0, 65535]"),
    ({"live": {"enabled": "yes"}}, "live.enabled", "true or false"),
    ({"live": {"scene_rate_hz": 0}}, "live.scene_rate_hz", "[0.5, 50]"),
    ({"live": {"backlog_messages": 1}}, "live.backlog_messages", "[16, 100000]"),
    ({"live": {"bind_adress": "0.0.0.0"}}, "live.bind_adress", "bind_address"),
]


@pytest.mark.parametrize(("data", "key", "allowed"), ERRORS,
                         ids=[e[1] + "-" + str(i) for i, e in enumerate(ERRORS)])
def test_every_error_is_one_line_naming_key_and_what_is_allowed(data, key, allowed):
    with pytest.raises(ConfigError) as e:
        config_from_dict(data)
    msg = _one_line(e)
    assert msg.startswith(key + ":"), msg
    assert allowed in msg, msg


def test_live_view_is_off_and_local_by_default_in_both_profiles_and_shipped_configs():
    from snamd.daemon_config import load_daemon_config

    repo = Path(__file__).resolve().parents[1]
    for cfg in (load_config(None), load_config(None, "thesis"),
                *(load_daemon_config(repo / "configs" / f).snam
                  for f in ("drone.yaml", "sim.yaml"))):
        assert cfg.live.enabled is False and cfg.live.bind_address == "127.0.0.1"
        assert cfg.live.port == 8765 and cfg.live.scene_rate_hz == 10.0
    on = config_from_dict({"live": {"enabled": True, "port": 0, "bind_address": "0.0.0.0"}})
    assert on.live.enabled and on.live.port == 0 and on.live.bind_address == "0.0.0.0"


def test_bad_profile_name_from_the_command_line():
    with pytest.raises(ConfigError) as e:
        config_from_dict({}, "lab")
    msg = _one_line(e)
    assert msg.startswith("profile:") and "'lab'" in msg and "snamd, thesis" in msg
    assert set(PROFILES) == {"snamd", "thesis"}


def test_thesis_f_release_equals_f_contact_is_allowed_but_not_above():
    config_from_dict({"thresholds": {"f_release_n": 1.5}})          # equal: fine
    with pytest.raises(ConfigError) as e:
        config_from_dict({"thresholds": {"f_release_n": 1.51}})
    assert _one_line(e).startswith("thresholds.f_release_n:")


def test_neutral_angle_checked_against_the_configured_arm_range():
    config_from_dict({"vehicle": {"arm_range_deg": 10, "arm_neutral_deg": [10, -10, 0, 0]}})
    with pytest.raises(ConfigError) as e:
        config_from_dict({"vehicle": {"arm_range_deg": 10,
                                      "arm_neutral_deg": [0, 0, -10.5, 0]}})
    msg = _one_line(e)
    assert msg.startswith("vehicle.arm_neutral_deg[2]:") and "[-10, 10]" in msg


@pytest.mark.parametrize("value", ["1.5", True, math.inf, math.nan])
def test_type_and_finiteness_errors_also_name_the_allowed_range(value):
    with pytest.raises(ConfigError) as e:
        config_from_dict({"thresholds": {"f_contact_n": value}})
    msg = _one_line(e)
    assert msg.startswith("thresholds.f_contact_n:") and "[0.05, 50]" in msg, msg


def test_type_error_in_a_list_names_the_allowed_range():
    with pytest.raises(ConfigError) as e:
        config_from_dict({"vehicle": {"arm_azimuth_deg": [45, "x", 225, 315]}})
    msg = _one_line(e)
    assert msg.startswith("vehicle.arm_azimuth_deg[1]:") and "[0, 360]" in msg, msg


@pytest.mark.parametrize(("data", "key", "allowed"), [
    ({"thresholds": {"f_contact_n": 10**400}}, "thresholds.f_contact_n", "[0.05, 50]"),
    ({"thresholds": {"f_contact_n": -(10**400)}}, "thresholds.f_contact_n", "[0.05, 50]"),
    ({"filters": {"moving_average_n": 10**400}}, "filters.moving_average_n", "[1, 1000]"),
    ({"vehicle": {"arm_neutral_deg": [10**400, 0, 0, 0]}}, "vehicle.arm_neutral_deg[0]",
     "[-30, 30]"),
])
def test_huge_integer_is_a_config_error(data, key, allowed):
    with pytest.raises(ConfigError) as e:
        config_from_dict(data)
    msg = _one_line(e)
    assert msg.startswith(key + ":") and "out of range" in msg and allowed in msg, msg
    assert len(msg) < 200, msg                    # the 401-digit number is not spelled out


def test_huge_integer_in_a_yaml_file(tmp_path: Path):
    p = tmp_path / "huge.yaml"
    p.write_text("thresholds:\n  f_des_n: 1" + "0" * 400 + "\n")
    with pytest.raises(ConfigError) as e:
        load_config(p)
    msg = _one_line(e)
    assert msg.startswith(str(p) + ": thresholds.f_des_n:") and "[0, 50]" in msg, msg


@pytest.mark.parametrize("key", ["bo\ngus", "bo\rgus", "tab\there"])
def test_unknown_key_with_a_control_character_is_still_one_line(key):
    with pytest.raises(ConfigError) as e:
        config_from_dict({"wrench": {key: 1}})
    msg = _one_line(e)
    assert msg.startswith(f"wrench.{key!r}: unknown key"), msg      # shown escaped
    assert "allowed: source" in msg
    with pytest.raises(ConfigError) as e:
        config_from_dict({key: 1})
    assert _one_line(e).startswith(f"{key!r}: unknown key")


def test_thesis_profile_does_not_pin_f_release():
    """The thesis profile used to pin f_release_n to 1.5, so overriding f_0 below 1.5 failed
    the consistency check on a key the user never set. Now it leaves f_release alone."""
    for f0 in (1.2, 2.0, 0.5):
        th = config_from_dict({"thresholds": {"f_contact_n": f0}}, "thesis").thresholds
        assert th.f_contact_n == f0
        assert th.f_release_n == 0.4 <= f0
    # the consistency check itself still applies to what the user does set
    with pytest.raises(ConfigError) as e:
        config_from_dict({"thresholds": {"f_contact_n": 1.2, "f_release_n": 1.3}}, "thesis")
    assert _one_line(e).startswith("thresholds.f_release_n:")


# --------------------------------------------------------------------------- file errors


def test_error_in_a_file_names_the_file_and_the_dotted_key(tmp_path: Path):
    p = tmp_path / "bad_value.yaml"
    p.write_text("wrench:\n  arm_timeout_s: 9\n")
    with pytest.raises(ConfigError) as e:
        load_config(p)
    msg = _one_line(e)
    assert msg.startswith(str(p) + ": wrench.arm_timeout_s:")
    assert "[0.01, 5]" in msg


def test_unknown_nested_key_in_a_file(tmp_path: Path):
    p = tmp_path / "typo.yaml"
    p.write_text("control:\n  yaw_adm_wn: 10\n")
    with pytest.raises(ConfigError) as e:
        load_config(p)
    msg = _one_line(e)
    assert str(p) in msg and "control.yaw_adm_wn: unknown key" in msg
    assert "yaw_adm_wn_rad_s" in msg


def test_non_finite_value_in_a_file(tmp_path: Path):
    p = tmp_path / "inf.yaml"
    p.write_text("thresholds:\n  f_map_n: .inf\n")
    with pytest.raises(ConfigError) as e:
        load_config(p)
    msg = _one_line(e)
    assert "thresholds.f_map_n" in msg and "finite" in msg


def test_invalid_yaml_names_the_file_and_the_line(tmp_path: Path):
    p = tmp_path / "broken.yaml"
    p.write_text("thresholds:\n  f_contact_n: 1.5\n  f_des_n: : 1\n")
    with pytest.raises(ConfigError) as e:
        load_config(p)
    msg = _one_line(e)
    assert str(p) in msg and "line 3" in msg and "YAML" in msg


def test_unclosed_flow_sequence_names_the_line(tmp_path: Path):
    p = tmp_path / "broken2.yaml"
    p.write_text("mapping:\n  grid_m: 0.01\nvehicle:\n  arm_neutral_deg: [1, 2\n")
    with pytest.raises(ConfigError) as e:
        load_config(p)
    msg = _one_line(e)
    assert str(p) in msg and "line " in msg


def test_top_level_not_a_mapping(tmp_path: Path):
    p = tmp_path / "list.yaml"
    p.write_text("- a\n- b\n")
    with pytest.raises(ConfigError) as e:
        load_config(p)
    msg = _one_line(e)
    assert str(p) in msg and "mapping" in msg


def test_missing_file_is_unreadable(tmp_path: Path):
    p = tmp_path / "nope.yaml"
    with pytest.raises(ConfigError) as e:
        load_config(p)
    msg = _one_line(e)
    assert str(p) in msg and "cannot read" in msg


def test_directory_is_unreadable(tmp_path: Path):
    with pytest.raises(ConfigError) as e:
        load_config(tmp_path)
    msg = _one_line(e)
    assert str(tmp_path) in msg and "cannot read" in msg


def test_consistency_error_from_a_file(tmp_path: Path):
    p = tmp_path / "hyst.yaml"
    p.write_text("thresholds:\n  f_contact_n: 1.0\n  f_release_n: 1.2\n")
    with pytest.raises(ConfigError) as e:
        load_config(p)
    msg = _one_line(e)
    assert str(p) in msg and "thresholds.f_release_n" in msg
    assert "thresholds.f_contact_n (1)" in msg
