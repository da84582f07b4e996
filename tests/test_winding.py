"""PathWinding: the turn of the vehicle's path in contact (snamd/winding.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from snamd.winding import PathWinding


def _walk(w: PathWinding, pts, holding=True, turning=False, lam=None) -> None:
    """Feed positions 1 cm apart along ``pts`` (lambda: the way of each leg)."""
    pts = np.asarray(pts, float)
    for a, b in zip(pts[:-1], pts[1:], strict=True):
        d = b - a
        n = max(int(np.linalg.norm(d) / 0.01), 1)
        u = d / np.linalg.norm(d) if lam is None else np.asarray(lam, float)
        for k in range(1, n + 1):
            w.update(a + d * k / n, u, holding, turning)


def test_a_loop_round_a_box_is_minus_a_full_turn():
    """Clockwise round a 1 x 1 m box (the wall on the right): -360 deg, whatever the
    headings' wrap; the count at the start of the last face is -270 deg."""
    w = PathWinding()
    sq = [(0, 0), (0, 1), (1, 1), (1, 0), (0, 0)]
    _walk(w, sq[:4])
    assert w.total_rad == pytest.approx(-math.pi, abs=0.05)
    _walk(w, sq[3:] + [(0, 0.5)])
    assert w.total_rad == pytest.approx(-2 * math.pi, abs=0.05)


def test_a_room_from_inside_turns_the_other_way():
    w = PathWinding()
    _walk(w, [(0, 0), (1, 0), (1, 1), (0, 1), (0, 0), (0.5, 0)])
    assert w.total_rad == pytest.approx(2 * math.pi, abs=0.05)


def test_a_turn_in_free_air_and_a_bounce_do_not_count():
    w = PathWinding()
    _walk(w, [(0, 0), (0, 1)])
    # a turn round a point in free air that finds no face, then Recover
    arc = [(0.2 * math.cos(a), 1 + 0.2 * math.sin(a)) for a in np.linspace(math.pi, -0.6, 40)]
    _walk(w, [(0, 1)] + arc, holding=False, turning=True)
    w.update(np.array(arc[-1]), None, False, False)
    assert w.total_rad == pytest.approx(0.0, abs=1e-9)
    # back on the wall it left, going the same way; a bounce back 5 cm on the way
    _walk(w, [(0, 1.2), (0, 1.6)])
    _walk(w, [(0, 1.6), (0, 1.55)], lam=(0.0, 1.0))
    _walk(w, [(0, 1.55), (0, 2.0)])
    assert w.total_rad == pytest.approx(0.0, abs=0.05)
    # a pivot that finds the next face counts once the face is held
    _walk(w, [(0, 2.0), (0.3, 2.3)], holding=False, turning=True)
    assert w.total_rad == pytest.approx(0.0, abs=0.05)
    _walk(w, [(0.3, 2.3), (0.6, 2.3)])
    assert w.total_rad == pytest.approx(-math.pi / 2, abs=0.05)
    w.reset()
    assert w.total_rad == 0.0
