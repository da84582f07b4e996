"""A fixed slice of the world suite (benchmarks/world_suite.py) in CI: generated worlds of
every family flown in lock-step, each judged as the suite judges it.

The convex families (a turned rectangle, a many-sided polygon, circles) must succeed by the
suite's criterion with the continuous contact normal (``control.normal_mode: continuous``):
the loop closed, >= 95 % of the reachable outline covered, >= 98 % of the points within
5 cm of a true surface, mean error <= 5 mm. Every family, in both normal modes, is held to
what the navigation guarantees on every world today (issue 9 keeps the concave block's and
the room's success rate as open targets): the map is precise and the flight ends beside the
obstacle, never out in the open. The worlds are fixed by their seeds, not picked after the
fact: the first of each family, and the second circle.
"""

from __future__ import annotations

import pytest

from benchmarks.curve_force import fly_pillar
from benchmarks.world_suite import AWAY_M, FlightJob, fly
from snamd.config import config_from_dict

CONVEX = [("rectangle", 0), ("polygon", 0), ("round", 0), ("round", 1)]
EVERY = [("rectangle", 0), ("polygon", 0), ("round", 0), ("concave", 0), ("room", 0)]


@pytest.fixture(scope="module")
def continuous(tmp_path_factory) -> str:
    p = tmp_path_factory.mktemp("cfg") / "continuous.yaml"
    p.write_text("control:\n  normal_mode: continuous\n")
    return str(p)


@pytest.mark.parametrize(("family", "world_seed"), CONVEX)
def test_convex_worlds_succeed_with_the_continuous_normal(family, world_seed, continuous):
    r = fly(FlightJob(family, world_seed, 0, config=continuous))
    assert r["end_reason"] == "loop_closed", r
    assert r["reachable"] == pytest.approx(1.0)        # a convex outline: all of it
    assert r["reach_coverage"] >= 0.95, r
    assert r["precision"] >= 0.98, r
    assert r["mean_error_m"] <= 0.005, r
    assert r["success"]
    assert not r["ended_away"]


@pytest.mark.parametrize("mode", ["axis", "continuous"])
@pytest.mark.parametrize(("family", "world_seed"), EVERY)
def test_every_world_is_mapped_precisely_and_the_flight_ends_beside_it(family, world_seed,
                                                                       mode, continuous):
    if mode == "continuous" and (family, world_seed) in CONVEX:
        pytest.skip("flown above, to a stricter criterion")
    r = fly(FlightJob(family, world_seed, 0, config=continuous if mode == "continuous"
                      else None))
    assert r["points"] > 0, r
    assert r["precision"] >= 0.95, r
    assert r["final_distance_m"] <= AWAY_M, r
    assert not r["ended_away"]


@pytest.mark.parametrize("radius_m", [0.25, 0.5, 1.2])
def test_a_pillar_is_followed_round_holding_the_contact_force(radius_m):
    """Issue 9: a curved wall followed continuously with the contact force held (1.25 N,
    RMS error <= 0.3 N on r = 0.5 m; here the issue's smallest and largest radii too),
    with ``control.follow_curves`` (opt-in). The true force (the simulator's) over
    Traversal's settled ticks; most of the flight is in Traversal, not in pivots round a
    polygon of short faces (without it: 49 %, 0.39 N)."""
    h = fly_pillar(radius_m, 0, config_from_dict({"control": {"follow_curves": True}},
                                                 "snamd"))
    assert h["end_reason"] == "loop_closed", h
    assert h["rms_err_n"] <= 0.3, h
    assert h["traversal_share"] >= 0.65, h
