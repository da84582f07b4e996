"""sim_bridge.reachability: the outline a guard disc can touch, against geometry by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_bridge.reachability import reachable_coverage, reachable_samples
from sim_bridge.worlds import load_world

R = 0.085          # XPLORER's guard radius


def world(tmp_path, body: str, start=(0.0, 0.0)):
    p = tmp_path / "w.yaml"
    p.write_text(f"name: t\nstart: [{start[0]}, {start[1]}, 0.0]\nobstacles:\n{body}")
    return load_world(p)


def share(w) -> float:
    parts = w.outline_samples(0.01)
    return float(reachable_samples(w, parts, R).mean())


def test_a_convex_box_is_reachable_all_round():
    assert share(load_world("box")) == 1.0


def test_a_square_room_loses_one_guard_radius_of_each_wall_at_each_corner(tmp_path):
    """Seen from inside, each right-angled corner hides r / tan(45 deg) = r of both walls
    from a disc of radius r."""
    side = 2.0
    w = world(tmp_path, "  - name: room\n    wall: [[-1, -1], [1, -1], [1, 1], [-1, 1], [-1, -1]]\n"
                        "    thickness: 0.02\n")
    expected = 1.0 - 8 * R / (4 * side)
    assert share(w) == pytest.approx(expected, abs=0.012)


def test_an_acute_corner_hides_more_than_a_right_angle(tmp_path):
    """A closed 60 deg wedge seen from inside hides r / tan(30 deg) = 0.147 m of each wall
    at its tip."""
    a = 3.0
    tip = (a, 0.0)
    left = (0.0, a * math.tan(math.radians(30)))
    right = (0.0, -a * math.tan(math.radians(30)))
    chain = ", ".join(f"[{x}, {y}]" for x, y in (left, tip, right, left))
    w = world(tmp_path, f"  - name: wedge\n    wall: [{chain}]\n", start=(1.0, 0.0))
    parts = w.outline_samples(0.01)
    s = np.concatenate([p for _, p in parts])
    reach = reachable_samples(w, parts, R)
    d_tip = np.hypot(s[:, 0] - tip[0], s[:, 1] - tip[1])
    hidden = R / math.tan(math.radians(30))          # 0.147 m
    assert not reach[d_tip < hidden - 0.02].any()
    assert reach[(d_tip > hidden + 0.02) & (d_tip < 1.0)].all()


def test_a_notch_narrower_than_the_guard_is_out_of_reach(tmp_path):
    """A U-shaped block with a 0.12 m notch (< 2 r = 0.17 m): the notch's bottom cannot be
    touched, its mouth's outer faces can."""
    w = world(tmp_path, "  - name: u\n    polygon: [[1, -0.5], [2, -0.5], [2, 0.5], [1, 0.5], "
                        "[1, 0.06], [1.5, 0.06], [1.5, -0.06], [1, -0.06]]\n")
    parts = dict(w.outline_samples(0.01))
    reach = dict(zip(parts, np.split(reachable_samples(w, list(parts.items()), R),
                                      np.cumsum([len(v) for v in parts.values()])[:-1]),
                     strict=True))
    bottom = [k for k, v in parts.items() if np.allclose(v[:, 0], 1.5)]
    assert bottom and not reach[bottom[0]].any()
    back = [k for k, v in parts.items() if np.allclose(v[:, 0], 2.0)]
    assert reach[back[0]].all()


def test_coverage_counts_only_the_reachable_outline(tmp_path):
    """Map points on every reachable sample of the square room: coverage of the reachable
    outline is 100 % while plain coverage would not be."""
    w = world(tmp_path, "  - name: room\n    wall: [[-1, -1], [1, -1], [1, 1], [-1, 1], [-1, -1]]\n"
                        "    thickness: 0.02\n")
    parts = w.outline_samples(0.01)
    s = np.concatenate([p for _, p in parts])
    reach = reachable_samples(w, parts, R)
    inward = s[reach] * (1 - 0.01 / np.abs(s[reach]).max(axis=1, keepdims=True))
    cov, reachable = reachable_coverage(w, inward, R)
    assert cov == pytest.approx(1.0)
    assert reachable == pytest.approx(reach.mean())
    none, _ = reachable_coverage(w, np.zeros((0, 3)), R)
    assert none == 0.0


def test_a_start_with_no_room_for_a_guard_is_an_error(tmp_path):
    w = world(tmp_path, "  - name: b\n    polygon: [[-1, -1], [1, -1], [1, 1], [-1, 1]]\n")
    with pytest.raises(ValueError, match="no room for a guard"):
        share(w)
