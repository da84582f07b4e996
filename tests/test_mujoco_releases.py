"""The navigation on MuJoCo's newer release as well as on the pinned one (issue 9).

``constraints.txt`` pins MuJoCo; ``.ci/install-mujoco-next`` (run by ``.ci/bootstrap
--test-infra``) puts the next release into ``.venv/mujoco-next``. These tests fly lock-step
missions in a child process with that release first on its path, so a release that breaks
the missions (4.1.0 once made ``corners`` give up) is seen before the pin moves. Where the
release is not installed they skip in one line.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NEXT_DIR = ROOT / ".venv" / "mujoco-next"

# one child: the release it imports, the collider at a wall's end, and two missions
CHILD = r"""
import json, sys, tempfile
import mujoco
import numpy as np
from sim_bridge.mission import run_sim
from sim_bridge.physics import XplorerSim
from sim_bridge.sim_config import PhysicsConfig
from sim_bridge.worlds import load_world
from snamd.config import VehicleConfig, load_config

out = {"version": mujoco.__version__, "file": mujoco.__file__}
sim = XplorerSim(load_world("corners"), VehicleConfig(), PhysicsConfig())
sim.data.qpos[:] = json.loads(sys.argv[1])
mujoco.mj_forward(sim.model, sim.data)
out["wall_end_dists_m"] = [float(sim.data.contact[c].dist) for c in range(sim.data.ncon)]
for world in ("box", "corners"):
    with tempfile.TemporaryDirectory() as d:
        res = run_sim(load_world(world), load_config(None, "snamd"), d, seed=0,
                      max_time_s=150.0, write_png=False, record=False)
    boxes = res.metrics["map"].get("boxes") or []
    out[world] = {"end_reason": res.end_reason.value if res.end_reason else None,
                  "coverage": res.metrics["map"]["coverage"],
                  "precision": res.metrics["map"]["precision"],
                  "area_accuracy": boxes[0]["area_accuracy"] if boxes else None}
print(json.dumps(out))
"""


def _installed_version() -> str | None:
    infos = sorted(NEXT_DIR.glob("mujoco-*.dist-info"))
    return infos[0].name[len("mujoco-"):-len(".dist-info")] if infos else None


@pytest.fixture(scope="module")
def next_release() -> dict:
    version = _installed_version()
    if version is None:
        pytest.skip(f"no newer MuJoCo in {NEXT_DIR} (bash .ci/install-mujoco-next)")
    from test_physics import _AT_A_WALLS_END_QPOS

    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(NEXT_DIR), str(ROOT), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
    p = subprocess.run([sys.executable, "-c", CHILD, json.dumps(_AT_A_WALLS_END_QPOS)],
                       capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    out = json.loads(p.stdout.strip().splitlines()[-1])
    out["installed"] = version
    return out


def test_the_child_flies_the_newer_release(next_release):
    import mujoco

    assert next_release["version"] == next_release["installed"]
    assert next_release["version"] != mujoco.__version__
    assert str(NEXT_DIR) in next_release["file"]


def test_the_newer_release_reads_a_touch_at_a_walls_end_as_a_touch(next_release):
    assert len(next_release["wall_end_dists_m"]) == 2
    assert min(next_release["wall_end_dists_m"]) > -1e-4


def test_box_and_corners_close_their_loops_on_the_newer_release(next_release):
    """Measured at code eb0cb5b on 4.1.0, seeds 0-9: box 10/10 (area accuracy
    99.01-99.34 %), corners 9/10 (seed 9 gave up); seed 0 is flown here."""
    box, corners = next_release["box"], next_release["corners"]
    assert box["end_reason"] == "loop_closed", box
    assert box["area_accuracy"] >= 0.99 and box["precision"] >= 0.98, box
    assert corners["end_reason"] == "loop_closed", corners
    assert corners["coverage"] >= 0.95 and corners["precision"] >= 0.98, corners
