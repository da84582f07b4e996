"""Test tiers, by where a test file sits in ARCHITECTURE.md's test layers.

Each file is one tier (marker): ``unit`` (pure pieces, fakes, no flight), ``sim``
(lock-step missions: core + physics), ``mavlink`` (faked or simulated MAVLink peers over
loopback), ``e2e`` (the daemon and the sim autopilot as processes, real time) and
``faults`` (tests/faults). Every tier but ``unit`` is also ``slow``, so

    pytest -m "not slow"      # the fast tier alone: the pure pieces
    pytest -m sim             # one tier

and plain ``pytest`` (CI) runs everything. Files that carry their own infrastructure
markers (``docker``, ``arm64``, ``px4``) are ``slow`` too. A test file not listed here
fails collection, so a new file has to be placed in a tier.
"""

from __future__ import annotations

from pathlib import Path

import pytest

TIERS: dict[str, str] = {
    "unit": "pure pieces and fakes, no flight, no sockets beyond a local pair",
    "sim": "lock-step missions: the core against the physics, faster than real time",
    "mavlink": "MAVLink peers (scripted or the sim autopilot) over loopback",
    "e2e": "the daemon and the sim autopilot as real processes, real time",
    "faults": "fault injection against the running daemon (tests/faults)",
}
SLOW_TIERS = {"sim", "mavlink", "e2e", "faults"}
INFRA_MARKERS = {"docker", "arm64", "px4"}

FILE_TIERS: dict[str, str] = {
    "test_config.py": "unit",
    "test_control.py": "unit",
    "test_core.py": "unit",
    "test_filters.py": "unit",
    "test_frames.py": "unit",
    "test_import_direction.py": "unit",
    "test_sim_plugins.py": "unit",
    "test_fsm.py": "unit",
    "test_fsm_continuous.py": "unit",
    "test_fsm_table.py": "unit",
    "test_core_purity.py": "unit",
    "test_reachability.py": "unit",
    "test_imu_arms.py": "unit",
    "test_map_writer.py": "unit",
    "test_mapping.py": "unit",
    "test_winding.py": "unit",
    "test_metrics.py": "unit",
    "test_physics.py": "unit",
    "test_mujoco_body.py": "unit",
    "test_recorder.py": "unit",
    "test_safety.py": "unit",
    "test_sdnotify.py": "unit",
    "test_systemd.py": "unit",
    "test_wrench.py": "unit",
    "test_worldgen.py": "unit",
    "test_replay.py": "sim",
    "test_sim_missions.py": "sim",
    "test_mujoco_releases.py": "sim",
    "test_world_slice.py": "sim",
    "test_arm_calibrate.py": "unit",
    "test_calibrate_cli.py": "mavlink",
    "test_mavlink_io.py": "mavlink",
    "test_sim_autopilot_mavlink.py": "mavlink",
    "test_e2e_daemon.py": "e2e",
    "test_signals.py": "e2e",
    "test_docker.py": "e2e",
    "test_arm64.py": "e2e",
    "test_px4.py": "e2e",
    "test_px4_faults.py": "unit",
    "test_explore.py": "unit",
    "test_explore_sim.py": "sim",
    "test_ground_texts.py": "unit",
    "test_obstacle_fit.py": "unit",
    "test_occupancy.py": "unit",
    "test_map_products.py": "sim",
    "test_plots.py": "unit",
    "test_report.py": "sim",
    "test_live.py": "sim",
    "test_statustext_e2e.py": "e2e",
}


def pytest_configure(config: pytest.Config) -> None:
    for name, doc in TIERS.items():
        config.addinivalue_line("markers", f"{name}: tier - {doc}")
    config.addinivalue_line("markers", "slow: every tier but unit (pytest -m 'not slow')")


def _tier(path: Path) -> str | None:
    if "faults" in path.parts:
        return "faults"
    return FILE_TIERS.get(path.name)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    unplaced = sorted({str(it.path) for it in items if _tier(Path(it.path)) is None})
    if unplaced:
        raise pytest.UsageError("test files with no tier in tests/conftest.py FILE_TIERS: "
                                + ", ".join(unplaced))
    for it in items:
        tier = _tier(Path(it.path))
        it.add_marker(getattr(pytest.mark, tier))
        if tier in SLOW_TIERS or INFRA_MARKERS & {m.name for m in it.iter_markers()}:
            it.add_marker(pytest.mark.slow)
