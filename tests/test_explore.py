"""The explore mission (issue 12): its planning grid, its phase table, a kinematic sweep
with nothing in the space (every phase in order, the space covered, home), and one room
flown in lock-step with the physics (walls and obstacles circled, home, ``explored``)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from snamd.config import config_from_dict
from snamd.explore import TRANSITIONS, ExploreMission, Phase, Step
from snamd.fsm import FsmInput
from snamd.plan_grid import BLOCKED_COST, PlanGrid
from snamd.types import EndReason, State

DT = 0.02


def _grid() -> PlanGrid:
    return PlanGrid((-2.0, -2.0), (2.0, 2.0), 0.1, 0.2, 0.35)


def _path_len(path) -> float:
    return float(sum(np.linalg.norm(np.diff(np.array(path), axis=0), axis=1)))


def test_cells_and_world_coordinates_agree():
    g = _grid()
    for xy in ((-1.95, -1.95), (0.0, 0.0), (1.234, -0.456), (1.99, 1.99)):
        i, j = g.cell_of(xy)
        c = g.centre_of(i, j)
        assert np.all(np.abs(c - xy) <= 0.05 + 1e-12)        # inside its own cell
    assert g.cell_of((-2.0, -2.0)) == (0, 0) and g.shape == (40, 40)
    assert not g.contains(*g.cell_of((2.05, 0.0)))            # +x past the bounds


def test_a_plan_goes_round_a_mapped_obstacle_not_through_it():
    g = _grid()
    wall = np.stack([np.full(30, 0.0), np.linspace(-1.0, 1.0, 30)], axis=1)   # x = 0
    g.mark_points(wall)
    path = g.plan((-1.0, 0.0), (1.0, 0.0))
    assert path is not None
    pts = np.array(path)
    np.testing.assert_allclose(pts[0], (-1.0, 0.0))
    np.testing.assert_allclose(pts[-1], (1.0, 0.0))
    # every point along the legs keeps the vehicle centre out of the wall's inflation
    for a, b in zip(pts[:-1], pts[1:], strict=True):
        for t in np.linspace(0.0, 1.0, 50):
            p = a + t * (b - a)
            assert np.min(np.linalg.norm(wall - p, axis=1)) > 0.35 - 0.1 * math.sqrt(2)
    # round the wall's end (y = +-1, inflated to 1.35): at least the two straight legs to
    # the inflated end, at most 10 % more (cells), never a detour of the whole grid
    shortest = 2 * math.hypot(1.0, 1.0 + 0.35)
    assert shortest - 0.1 < _path_len(path) < 1.1 * shortest
    assert len(path) <= 6                                     # pulled tight: a few legs


def test_a_plan_from_inside_an_inflation_leaves_it_by_the_short_way():
    g = _grid()
    g.mark_points(np.array([[0.0, 0.0]]))
    path = g.plan((0.2, 0.0), (1.5, 0.0))                    # starts pressed on the point
    assert path is not None and _path_len(path) < 1.4
    assert BLOCKED_COST > 10


def test_known_only_plans_never_cross_unknown_space():
    g = _grid()
    assert g.plan((-1.0, 0.0), (1.0, 0.0), known_only=True) is None
    for x in np.linspace(-1.0, 1.0, 41):
        g.mark_free((x, 0.0))
    path = g.plan((-1.0, 0.0), (1.0, 0.0), known_only=True)
    assert path is not None and _path_len(path) == pytest.approx(2.0, abs=1e-9)


def test_polygons_block_their_inside_or_their_outside():
    g = _grid()
    square = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])
    g.block_polygon(square, inside=True)
    assert g.is_blocked((0.0, 0.0)) and not g.is_blocked((1.0, 0.0))
    h = _grid()
    h.block_polygon(square, inside=False)
    assert not h.is_blocked((0.0, 0.0)) and h.is_blocked((1.0, 0.0))


def test_the_phase_table_reaches_done_from_every_phase():
    for phase in Phase:
        if phase != Phase.DONE:
            assert TRANSITIONS[(phase, Step.STOPPED)] == Phase.DONE
    assert TRANSITIONS[(Phase.HOME, Step.HOME_REACHED)] == Phase.DONE
    for p in (Phase.SEEK, Phase.FENCE, Phase.SWEEP, Phase.CIRCLE):
        assert TRANSITIONS[(p, Step.TIME_UP)] == Phase.HOME
    # every step a handler can report names an entry of the table
    used = {s for (_, s) in TRANSITIONS}
    assert used == set(Step)


def _kinematic_flight(cfg, t_max_s: float):
    """A vehicle that is where it was told one tick ago (no physics, nothing to touch)."""
    m = ExploreMission(cfg)
    pos, yaw = np.zeros(2), 0.0
    path, phases = [pos.copy()], []
    t = 0.0
    while t < t_max_s:
        out = m.step(FsmInput(t, DT, pos.copy(), yaw, 0.0, np.zeros(2)))
        if not phases or phases[-1] != m.phase:
            phases.append(m.phase)
        if out.state == State.DONE:
            break
        pos = out.setpoint_xy_m.copy()
        yaw = out.yaw_sp_rad
        path.append(pos.copy())
        t += DT
    return m, np.array(path), phases, t


def test_an_empty_space_is_fenced_swept_and_left_at_the_start():
    cfg = config_from_dict({"mission": {"kind": "explore", "max_time_s": 3000.0, "explore": {
        "bounds_min_enu_m": [-1.5, -1.0], "bounds_max_enu_m": [2.0, 1.5]}}})
    m, path, phases, t = _kinematic_flight(cfg, 3000.0)
    assert phases == [Phase.SEEK, Phase.FENCE, Phase.SWEEP, Phase.HOME, Phase.DONE]
    assert m.end_reason == EndReason.EXPLORED and m.state == State.DONE
    assert np.linalg.norm(path[-1]) <= cfg.mission.explore.home_tolerance_m
    ex = cfg.mission.explore
    lo = np.array(ex.bounds_min_enu_m) + m.radius_m + ex.wall_margin_m
    hi = np.array(ex.bounds_max_enu_m) - m.radius_m - ex.wall_margin_m
    # never a centre outside the inset bounds: the bounds are walls, turned at untouched
    assert np.all(path >= lo - 1e-6) and np.all(path <= hi + 1e-6)
    # the swept footprint covers the inset space: no spot farther from the path than the
    # lane spacing (nothing as wide as the guard span fits unseen between two lanes)
    xs, ys = np.meshgrid(np.linspace(lo[0], hi[0], 25), np.linspace(lo[1], hi[1], 25))
    probe = np.stack([xs.ravel(), ys.ravel()], axis=1)
    d = np.min(np.linalg.norm(probe[:, None, :] - path[None, ::5, :], axis=-1), axis=1)
    assert d.max() <= ex.lane_spacing_m
    assert m.retouches == 0 and m.circles == 0


def test_the_time_bound_sends_it_home_with_time_left():
    cfg = config_from_dict({"mission": {"kind": "explore", "max_time_s": 60.0, "explore": {
        "bounds_min_enu_m": [-3.0, -3.0], "bounds_max_enu_m": [3.0, 3.0]}}})
    m, path, phases, t = _kinematic_flight(cfg, 120.0)
    assert phases[-2:] == [Phase.HOME, Phase.DONE]
    assert m.end_reason == EndReason.MAX_TIME and t <= 60.0
    assert np.linalg.norm(path[-1]) <= cfg.mission.explore.home_tolerance_m


def test_each_circle_gets_the_overlap_and_a_time_bound_for_the_rooms_walls():
    """A circle's machine runs the circumnavigation with ``circle_overlap_m`` past its
    loop closure, and a time bound large enough for the walls of a room that fills the
    bounds (at least ``circle_max_time_s``)."""
    small = ExploreMission(config_from_dict({"mission": {"kind": "explore", "explore": {
        "bounds_min_enu_m": [-1.0, -1.0], "bounds_max_enu_m": [1.0, 1.0]}}}))
    big_cfg = config_from_dict({"mission": {"kind": "explore", "explore": {
        "bounds_min_enu_m": [-5.0, -4.0], "bounds_max_enu_m": [5.0, 4.0],
        "circle_overlap_m": 0.3}}})
    big = ExploreMission(big_cfg)
    assert small._circle_cfg.mission.max_time_s == small.ex.circle_max_time_s == 240.0
    walls_s = 1.2 * 36.0 / big_cfg.control.traverse_speed_m_s
    assert big._circle_cfg.mission.max_time_s == pytest.approx(walls_s)
    assert big._circle_cfg.mission.loop_overlap_m == 0.3
    assert small._circle_cfg.mission.loop_overlap_m == 0.5
    assert small._circle_cfg.mission.kind == "circumnavigate"


def test_a_new_path_gets_its_whole_dwell():
    """A path left while dwelling at its end (a touch) does not shorten the next one's:
    a back-off that ended early left the vehicle pressed on a wall, to turn into it."""
    m = ExploreMission(config_from_dict({"mission": {"kind": "explore"}}))
    m._set_path([np.zeros(2), np.array([0.1, 0.0])], "seek")
    m._dwell_s = 2.9
    m._set_path([np.zeros(2), np.array([-0.2, 0.0])], "backoff")
    inp = FsmInput(0.0, DT, np.zeros(2), 0.0, 0.0, np.zeros(2))
    for _ in range(int(1.5 / DT)):          # the carrot is there in 0.8 s, the vehicle not
        assert m._follow(inp, np.zeros(2))
    assert m.path_i == 1 and m._dwell_s > 0.0


def test_a_circle_that_closes_on_itself_away_from_its_first_contact_is_a_loop():
    """The path of a circle that lost its obstacle and went round the room's wall comes
    back to itself, not to its first contact: that loop (and only it) is found; a path
    retraced after a reversal encloses nothing and is not one."""
    m = ExploreMission(config_from_dict({"mission": {"kind": "explore"}}))

    def sampled(corners, step=0.05):
        pts = []
        for a, b in zip(corners[:-1], corners[1:], strict=True):
            n = max(1, int(np.ceil(np.linalg.norm(np.subtract(b, a)) / step)))
            pts += [np.asarray(a, float) + (np.subtract(b, a)) * i / n for i in range(n)]
        return pts + [np.asarray(corners[-1], float)]

    # 1 m to the wall, then round a 1.5 x 1.5 m loop back to the point 1.2 m along
    m._circle_path = sampled([(0, 0), (1.2, 0), (1.5, 0), (1.5, 1.5), (0, 1.5), (0, 0.0),
                              (1.2, 0.0)])
    m._circle_touching = [True] * len(m._circle_path)     # every sample in contact
    k = m._self_loop_at()
    assert k is not None and np.linalg.norm(m._circle_path[k] - (1.2, 0.0)) < 0.12
    m._circle_path = m._circle_path[:-40]         # on the way back, at (0, 0.5)
    m._circle_touching = m._circle_touching[:-40]
    assert m._self_loop_at() is None
    m._circle_path = sampled([(0, 0), (3.0, 0.0), (1.0, 0.02)])     # out and back
    m._circle_touching = [True] * len(m._circle_path)
    assert m._self_loop_at() is None


def test_a_touch_on_the_way_home_backs_off_and_plans_again():
    """Home over known cells can still clip a corner: pressed there with the carrot held
    d_step ahead, the vehicle stayed till the time bound. It backs off along the push,
    marks the place and plans home again; after HOME_TOUCHES_MAX it holds where it is."""
    cfg = config_from_dict({"mission": {"kind": "explore", "explore": {
        "bounds_min_enu_m": [-3.0, -3.0], "bounds_max_enu_m": [3.0, 3.0]}}})
    m = ExploreMission(cfg)
    free = FsmInput(0.0, DT, np.zeros(2), 0.0, 0.0, np.zeros(2))
    m.step(free)
    for x in np.arange(0.0, 1.5, 0.05):                 # flown out along +x: known free
        m.grid.mark_free(np.array([x, 0.0]))
    m.phase = Phase.HOME
    pos = np.array([1.4, 0.0])
    m._plan_home(pos, [])
    assert m.goal_kind == "home"
    pressed = FsmInput(1.0, DT, pos, math.pi, 0.0, np.array([-2.0, 0.0]))  # a wall at -x
    out = m.step(pressed)
    assert m.goal_kind == "backoff" and m.phase == Phase.HOME
    assert any("on the way home" in e for e in out.events)
    back = m.path[-1]
    assert back[0] > pos[0] + 0.15                      # along the push, away from it
    assert m.grid.is_blocked(pos - np.array([m.half_width_m, 0.0]))
    for _ in range(m.HOME_TOUCHES_MAX - 1):             # it keeps touching: then holds
        m._set_path([pos, pos], "home")
        m.step(pressed)
    texts, t, p = [], 2.0, pos
    while m.phase != Phase.DONE and t < 12.0:           # flies the last back-off, then holds
        out = m.step(FsmInput(t, DT, p, math.pi, 0.0, np.zeros(2)))
        texts += out.events
        p, t = out.setpoint_xy_m.copy(), t + DT
    assert m.phase == Phase.DONE and m.end_reason == EndReason.EXPLORED
    assert any("touches on the way home; holding here" in e for e in texts)


def test_stop_ends_it_where_it_is():
    cfg = config_from_dict({"mission": {"kind": "explore"}})
    m = ExploreMission(cfg)
    m.step(FsmInput(0.0, DT, np.zeros(2), 0.0, 0.0, np.zeros(2)))
    m.step(FsmInput(DT, DT, np.array([0.01, 0.0]), 0.0, 0.0, np.zeros(2)))
    m.stop(0.04)
    assert m.state == State.DONE and m.end_reason == EndReason.STOPPED
    np.testing.assert_allclose(m.sp_xy, (0.01, 0.0))


def test_explore_config_errors_name_the_key_and_the_range():
    from snamd.config import ConfigError
    from snamd.daemon_config import daemon_config_from_dict

    with pytest.raises(ConfigError, match=r"mission\.explore\.bounds_max_enu_m\[1\].*1 m above"):
        config_from_dict({"mission": {"explore": {"bounds_min_enu_m": [0, 0],
                                                  "bounds_max_enu_m": [3, 0.5]}}})
    with pytest.raises(ConfigError, match=r"mission\.explore\.lane_spacing_m.*\[0\.05, 5\]"):
        config_from_dict({"mission": {"explore": {"lane_spacing_m": 0.0}}})
    with pytest.raises(ConfigError, match=r"mission\.kind.*circumnavigate, explore"):
        config_from_dict({"mission": {"kind": "wander"}})
    with pytest.raises(ConfigError, match=r"inside the geofence.*\[-5, 5\] \(x\)"):
        daemon_config_from_dict({"mission": {"kind": "explore", "explore": {
            "bounds_max_enu_m": [6.0, 4.0]}}})
    # the same bounds with a circumnavigation are not planned on: no error
    daemon_config_from_dict({"mission": {"explore": {"bounds_max_enu_m": [6.0, 4.0]}}})


def test_the_demo_gives_the_daemon_the_world_as_bounds_inside_its_geofence():
    from sim_bridge.demo import demo_daemon_config
    from sim_bridge.explore_setup import with_explore, world_extent_m
    from sim_bridge.worlds import load_world
    from snamd.daemon_config import daemon_config_from_dict

    world = load_world("room_4obs")
    lo, hi = world_extent_m(world)
    np.testing.assert_allclose(lo, (-1.0, -2.5))
    np.testing.assert_allclose(hi, (5.0, 2.5))
    data = demo_daemon_config(None, mav_port=1, arm_port=2, speed=1.0, profile=None,
                              max_time_s=None, explore_world=world)
    cfg = daemon_config_from_dict(data)             # valid: bounds inside the geofence
    ex = cfg.snam.mission.explore
    assert cfg.snam.mission.kind == "explore"
    assert ex.bounds_min_enu_m[0] < -1.0 and ex.bounds_max_enu_m[0] > 5.0
    assert cfg.daemon.geofence_max_enu_m[0] > ex.bounds_max_enu_m[0]
    # a user's own bounds are kept, and the lock-step sim does the same
    mine = {"mission": {"explore": {"bounds_min_enu_m": [-1.5, -3.0],
                                    "bounds_max_enu_m": [4.0, 3.0]}}}
    data = demo_daemon_config(mine, mav_port=1, arm_port=2, speed=1.0, profile=None,
                              max_time_s=None, explore_world=world)
    assert data["mission"]["explore"]["bounds_max_enu_m"] == [4.0, 3.0]
    snam = with_explore(config_from_dict({}), world)
    assert snam.mission.kind == "explore" and snam.mission.explore.bounds_max_enu_m[1] > 2.5


def test_the_sim_and_the_demo_give_a_room_twenty_minutes_unless_told():
    """An explore mission whose config keeps the default time bound (one obstacle's
    600 s) gets ``explore_setup.MAX_TIME_S`` in the sim and the demo: room_4obs needs ~10
    min and the demo's 600 s once ended it ``max_time`` with two obstacles unvisited."""
    from sim_bridge.demo import demo_daemon_config
    from sim_bridge.explore_setup import MAX_TIME_S, with_explore
    from sim_bridge.worlds import load_world

    world = load_world("room_4obs")
    assert with_explore(config_from_dict({}), world).mission.max_time_s == MAX_TIME_S == 1200
    told = config_from_dict({"mission": {"max_time_s": 900.0}})
    assert with_explore(told, world).mission.max_time_s == 900.0
    data = demo_daemon_config(None, mav_port=1, arm_port=2, speed=1.0, profile=None,
                              max_time_s=None, explore_world=world)
    assert data["mission"]["max_time_s"] == MAX_TIME_S
    data = demo_daemon_config({"mission": {"max_time_s": 700.0}}, mav_port=1, arm_port=2,
                              speed=1.0, profile=None, max_time_s=None, explore_world=world)
    assert data["mission"]["max_time_s"] == 700.0
    data = demo_daemon_config(None, mav_port=1, arm_port=2, speed=1.0, profile=None,
                              max_time_s=300.0, explore_world=world)
    assert data["mission"]["max_time_s"] == 300.0
