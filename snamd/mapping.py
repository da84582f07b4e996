"""Mappers: turn contact into obstacle-boundary points (world frame, metres).

One interface, two mappers. The core calls ``update`` every tick while mapping is active
(armed and the force above f_map, released below f_map_stop on both axes).

* :class:`BlockMapper` - the thesis' Algorithm 4, a faithful baseline: a 0.25 x 0.08 x
  0.5 m block of points (10,000) behind the wall from the bounding-box edge 0.21 m along
  C_n, one per block length travelled, at the thesis' 30 Hz, and a right-angled corner
  block (30,000) with its vertex on the corner where lambda turns in the world; where this
  departs from the text (a block centred on the edge, a corner block 0.417 m along the
  bisector) and why, see the class.
* :class:`ContactMapper` - ours: the actual contact point on the rim of each touching guard,
  ``c_i + r_g * (-f_i / |f_i|)`` in the body frame (a circular guard touches where the
  force through its centre meets the rim), with ``c_i`` the guard centre *after* the arm's
  bend. With no arm sensors the touching guards are the ones whose rim reaches furthest
  towards the obstacle (the support point of the guards in the direction ``-f``). Points are
  de-duplicated on a ``grid_m`` grid, so the map grows with wall length, not flight time.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Protocol

import numpy as np

from .config_schema import MappingConfig
from .frames import angle_between, angle_diff, rot_body_to_world
from .geometry import RunningLine
from .vehicle import VehicleGeometry


class Mapper(Protocol):
    def update(self, *, pos_enu_m: np.ndarray, yaw_rad: float, f_body_n: np.ndarray,
               guard_f_body_n: np.ndarray | None, bend_rad: np.ndarray | None,
               contact_normal_body: np.ndarray | None, corner: bool,
               prev_contact_normal_body: np.ndarray | None,
               move_dir_body: np.ndarray | None = None, face_id: int | None = None,
               guard_normal_body: np.ndarray | None = None) -> np.ndarray:
        """New map points (N, 3) for this tick."""
        ...


def _to_world(pos: np.ndarray, yaw: float, pts_b: np.ndarray) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    x = pos[0] + c * pts_b[:, 0] - s * pts_b[:, 1]
    y = pos[1] + s * pts_b[:, 0] + c * pts_b[:, 1]
    z = pos[2] + (pts_b[:, 2] if pts_b.shape[1] > 2 else 0.0)
    return np.stack([x, y, np.broadcast_to(z, x.shape)], axis=1)


class _Sample(NamedTuple):
    """A guard's contact sample not yet confirmed: the point, the guard's centre and
    the normal its point was put along (world), and whether that was the guard's own
    (``ContactMapper._path_normal_points``) rather than the arm model's body axis."""

    p: np.ndarray
    c: np.ndarray
    d: np.ndarray
    own: bool


class _Pt(NamedTuple):
    """A confirmed contact sample and its slot: (face, 1 cm step along the face)."""

    p: np.ndarray
    key: tuple[int | None, int, int]


def _off_line_m(pts: np.ndarray, line: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    c, d = line
    rel = pts[:, :2] - c
    return np.abs(rel[:, 0] * d[1] - rel[:, 1] * d[0])


def _straight_filter(pts: list[_Pt], face: RunningLine,
                     slot_sums: dict[tuple, list]) -> list[_Pt]:
    """On a long straight face, the points to keep: what the sensors got wrong is not
    wall. Dropped is a sample more than ``OFF_LINE_M`` off the face's fitted line, and one
    whose slot's mean (the point the map will hold, see ``ContactMapper._dedup``) is more
    than ``OFF_LINE_MEAN_M`` off it. A face is straight when its points' spread across the
    fitted line is under 3 % of their spread along it (a wall, not a curve).

    Why two bounds: a sample's noise across the wall is 1.5-1.8 mm RMS in the lock-step
    simulator, a slot's mean of several samples 0.6-0.7 mm; a guard rolling round a
    convex corner is 4-6 mm off, within a sample's spread but far outside a mean's, and
    those few points set an outline's extent (a box's dimensions, its area accuracy)."""
    if not pts or not _can_judge(face):
        return pts
    fit = face.fit()
    if fit is None or fit[1] > 0.03:
        return pts
    keep = _off_line_m(np.asarray([q.p for q in pts]), fit[0]) <= OFF_LINE_M
    means = np.asarray([_slot_mean(slot_sums, q) for q in pts])
    keep &= _off_line_m(means, fit[0]) <= OFF_LINE_MEAN_M
    return [q for q, k in zip(pts, keep, strict=True) if k]


def _slot_mean(slot_sums: dict[tuple, list], q: _Pt) -> np.ndarray:
    acc = slot_sums.get(q.key)
    return acc[0] / acc[1] if acc is not None and acc[1] else q.p


CORNER_ON_LINE_M = 0.01       # a corner cut before lies on a face's line (see flush)
OFF_LINE_M = 0.006
OFF_LINE_MEAN_M = 0.003
STRAIGHT_MIN_POINTS = 10
STRAIGHT_MIN_SPAN_M = 0.3


def _can_judge(face: RunningLine) -> bool:
    """Enough of a face to tell a straight wall from a curve (:func:`_straight_filter`)."""
    return face.n >= STRAIGHT_MIN_POINTS and face.span >= STRAIGHT_MIN_SPAN_M


def _intersect(l1: tuple[np.ndarray, np.ndarray], l2: tuple[np.ndarray, np.ndarray]
               ) -> np.ndarray | None:
    (c1, d1), (c2, d2) = l1, l2
    m = np.array([[d1[0], -d2[0]], [d1[1], -d2[1]]])
    if abs(np.linalg.det(m)) < 0.3:          # nearly parallel: no corner to speak of
        return None
    t = np.linalg.solve(m, c2 - c1)
    return c1 + t[0] * d1


class ContactMapper:
    """Contact points on the guard rims, de-duplicated; see the module docstring.

    Two physical filters on top, both about the *ends of faces*:

    1. A guard's spring unloads as the guard passes the edge where a face ends, and the
       guard rolls round the edge for a few centimetres while the arm model, which takes
       the normal along C_n, puts the point on the rim beyond the edge. So a guard's
       points are held until the same guard has touched again ``CONFIRM_M`` further along
       lambda, and dropped if it leaves the face first (for more than ``BREAK_M`` of the
       vehicle's travel: a guard sharing the load flickers on and off a face).
    2. What is left of a roll still reaches a centimetre or two past the edge, more than
       the 1 % a box's dimensions are measured to. But the edge is where the face's line
       meets the next face's line, and both lines are known to a millimetre. So the last
       ``TAIL_M`` of a face and the first ``TAIL_M`` of the next are held until the next
       face's line is known (``LINE_M`` of it), then cut at the two lines' intersection.
       A mission's end, or a next face that never grows long enough, releases them uncut.

    Held points are map data not yet vouched for; they are released by :meth:`flush`.

    Curves: a guard's point goes along its own surface normal, square to the path its
    centre slides on, where that differs from the arm model's body axis
    (:meth:`_path_normal_points`), and the 1 cm slots that average the samples follow the
    way lambda turns (:meth:`_slot_key`).
    """

    CONFIRM_M = 0.05
    SAME_LINE_M = 0.02
    PATH_NORMAL_M = 0.05
    PATH_NORMAL_MIN_DEG = 8.0
    PATH_NORMAL_MAX_DEG = 35.0
    PATH_TRACE_MAX = 400
    SLOT_TURN_DEG = 30.0
    BREAK_M = 0.03
    TAIL_M = 0.12
    LINE_M = 0.10
    EDGE_MARGIN_M = 0.0

    def __init__(self, geom: VehicleGeometry, cfg: MappingConfig, min_force_n: float = 0.3,
                 along_face: bool = False):
        self.geom = geom
        self.cfg = cfg
        self.min_force_n = min_force_n
        # ``along_face``: how far a guard has gone is measured along the face's own
        # direction (fixed when the face began), not the current lambda; the continuous
        # normal uses it, its lambda turning within a face. Either way it is the
        # displacement of the guard's contact point (see update).
        self.along_face = along_face
        self.cells: set[tuple[int, int]] = set()
        self._face: int | None = None
        self._pending: dict[int, list[_Sample]] = {}
        self._off_xy: dict[int, np.ndarray] = {}    # where a pending guard let go
        self._trace: dict[int, list[np.ndarray]] = {}   # a touching guard's centre path
        self._slot_fam = 0                        # see _slot_key
        self._cos_min = math.cos(math.radians(self.PATH_NORMAL_MIN_DEG))   # _chord_normal
        self._cos_max = math.cos(math.radians(self.PATH_NORMAL_MAX_DEG))
        # current face: its direction, its points (for its line), and held points
        self._lam_w: np.ndarray | None = None
        self._face_pts: list[np.ndarray] = []
        self._line = RunningLine()
        self._held: list[np.ndarray] = []         # this face's tail, not yet released
        self._held_s: list[float] = []            # their positions along lambda
        self._head_s: float | None = None         # this face's corner cut, along lambda
        self._prev: tuple[tuple[np.ndarray, np.ndarray], np.ndarray, list] | None = None
        self._acc: dict[tuple, list] = {}
        self._slots: set[tuple] = set()
        self._corners: list[np.ndarray] = []      # every corner cut so far (world x, y)

    def contact_points_body(self, f_body_n: np.ndarray, guard_f_body_n: np.ndarray | None,
                            bend_rad: np.ndarray | None,
                            guard_normal_body: np.ndarray | None = None
                            ) -> tuple[np.ndarray, np.ndarray]:
        """(guard indices (K,), contact points (K, 2)) on the guard rims, body frame."""
        g = self.geom
        bends = None if bend_rad is None else np.where(np.isfinite(bend_rad), bend_rad, 0.0)
        centres = g.guard_centres_body_m(bends)
        if guard_f_body_n is not None:
            idx, pts = [], []
            for i, fi in enumerate(guard_f_body_n):
                n = float(np.linalg.norm(fi))
                if n >= max(self.cfg.min_guard_force_n, 1e-9):
                    # the touching point is along the contact *normal* (the force also
                    # carries the sliding friction, which tilts it)
                    d = fi / n if guard_normal_body is None else guard_normal_body[i]
                    idx.append(i)
                    pts.append(centres[i] - g.guard_radius_m * d)
            return np.asarray(idx, int), np.asarray(pts).reshape(-1, 2)
        n = float(np.linalg.norm(f_body_n))
        if n < self.min_force_n:
            return np.zeros(0, int), np.zeros((0, 2))
        u = -np.asarray(f_body_n) / n           # towards the obstacle
        support = centres @ u
        touching = np.flatnonzero(support >= support.max() - 0.01)
        return touching, centres[touching] + g.guard_radius_m * u

    def update(self, *, pos_enu_m, yaw_rad, f_body_n, guard_f_body_n, bend_rad,
               contact_normal_body=None, corner=False, prev_contact_normal_body=None,
               move_dir_body=None, face_id=None, guard_normal_body=None) -> np.ndarray:
        idx, pts_b = self.contact_points_body(f_body_n, guard_f_body_n, bend_rad,
                                              guard_normal_body)
        pos = np.asarray(pos_enu_m, float).copy()
        if self.cfg.height_m != 0.0:
            pos[2] = self.cfg.height_m
        w = _to_world(pos, yaw_rad, pts_b) if len(pts_b) else np.zeros((0, 3))
        if face_id != self._face:
            self._trace = {}     # a path normal from this face's slide only (not a pivot)
        if guard_f_body_n is not None:
            w, cw, dw, own = self._path_normal_points(idx, w, pos, yaw_rad, bend_rad,
                                                      guard_f_body_n, guard_normal_body)
        else:
            cw, dw, own = w, np.zeros((len(w), 2)), np.ones(len(w), bool)
        if move_dir_body is None:
            return self._dedup(list(w))
        c, s = math.cos(yaw_rad), math.sin(yaw_rad)
        lam_b = np.asarray(move_dir_body, float)
        lam_w = np.array([c * lam_b[0] - s * lam_b[1], s * lam_b[0] + c * lam_b[1]])
        out: list[np.ndarray] = []
        confirmed: list[np.ndarray] = []
        if face_id != self._face:
            if corner:            # concave corner: the old face reached the new wall
                for lst in self._pending.values():
                    confirmed += [q.p for q in lst]
            self._pending = {}
            self._off_xy = {}
            self._end_face(out, confirmed)
            # those were the old face's: added to the new one as well, they put the old
            # wall into the new face's line, which then never fitted and never cut a corner
            confirmed = []
            self._face = face_id
            self._lam_w = lam_w
            self._line = RunningLine(lam_w)
            self._head_s = None
        touching = set(int(i) for i in idx)
        for g in list(self._pending):
            if g in touching:
                self._off_xy.pop(g, None)
                continue
            # left the face before confirming: edge roll-off. A break shorter than
            # BREAK_M of the vehicle's travel is not: a guard sharing a face's load with
            # another flickers on and off it (a room's corner, the vehicle creeping out of
            # it: the new face's trailing guard touched for 1.2 s over 3.4 cm, paused, and
            # every time its points went; 80 % of what the rooms missed was just after a
            # concave corner). A roll-off's stray points beyond the edge are the corner
            # cut's (filter 2) and the straight filter's to drop.
            off = self._off_xy.setdefault(g, pos[:2].copy())
            if float(np.linalg.norm(pos[:2] - off)) > self.BREAK_M:
                del self._pending[g]
                del self._off_xy[g]
        # how far the guard has gone on since a sample: the displacement of its contact
        # point along the way it moves now. (Not the difference of the two points'
        # coordinates along lambda, each taken with its own lambda: in axis mode lambda is
        # a body axis and turns with the yaw, and that difference then moved with where
        # the world's origin happened to be - round the tight end of a generated ellipse,
        # the vehicle turning with the curve, a guard's 148 samples over 3 s never
        # "went on" and 16 cm of the outline went unmapped.)
        ahead_w = self._lam_w if self.along_face else lam_w
        # the slots' direction family: lambda's turn since the face began, in SLOT_TURN_DEG
        turn = angle_between(self._lam_w, lam_w)
        self._slot_fam = int(round(math.degrees(turn) / self.SLOT_TURN_DEG))
        for k, (g, p) in enumerate(zip(idx, w, strict=True)):
            lst = self._pending.setdefault(int(g), [])
            lst.append(_Sample(p, cw[k, :2].copy(), dw[k], bool(own[k])))
            while lst and float((p[:2] - lst[0].p[:2]) @ ahead_w) >= self.CONFIRM_M:
                confirmed.append(self._own_normal_point(lst.pop(0), cw[k, :2]))
        self._confirm_behind(idx, w, ahead_w, confirmed)
        self._add_to_face(confirmed, out)
        return self._dedup(out)

    def _path_normal_points(self, idx: np.ndarray, w: np.ndarray, pos: np.ndarray,
                            yaw_rad: float, bend_rad: np.ndarray | None,
                            guard_f_body_n: np.ndarray,
                            guard_normal_body: np.ndarray | None
                            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(points, guard centres, arm-model normals (world), own-normal flags) of the
        touching guards: each point put where its *own* surface normal meets its
        rim when that is known better than the arm model's.

        The arm model's normal is a body axis (snamd/wrench.py: exact on a wall the body
        is square to). On a curve it is not: two guards 0.26 m apart on a pillar of
        r = 0.25 m each touch 23 deg off the axis, and ``c - r_g d`` then lies 7 mm
        outside the pillar (generated circles: mean error 5.4 mm, over the 5 mm bound).
        A guard sliding on a surface moves its centre parallel to it, so the normal at its
        contact is square to the way its centre has gone over the last ``PATH_NORMAL_M``
        (world frame, odometry and bend included; 2-3 deg of noise over that baseline,
        half the chord's angle of lag on a curve). It is used when it differs from the
        axis by ``PATH_NORMAL_MIN_DEG`` to ``PATH_NORMAL_MAX_DEG``: below, the axis is the
        better of the two (a wall the body is square to), above, the centre did not slide
        on the surface (pushed off it, or a pivot swinging it round an edge).
        """
        touching = {int(i) for i in idx}
        for g in list(self._trace):
            if g not in touching:
                del self._trace[g]
        n_t = len(idx)
        dw = np.zeros((n_t, 2))
        own = np.zeros(n_t, bool)
        if not n_t:
            return w, w, dw, own
        bends = None if bend_rad is None else np.where(np.isfinite(bend_rad), bend_rad, 0.0)
        cw = _to_world(pos, yaw_rad, self.geom.guard_centres_body_m(bends)[idx])
        rot = rot_body_to_world(yaw_rad)
        out = w.copy()
        for k, g in enumerate(int(i) for i in idx):
            d_b = guard_normal_body[g] if guard_normal_body is not None else \
                guard_f_body_n[g] / max(float(np.linalg.norm(guard_f_body_n[g])), 1e-12)
            dw[k] = rot @ d_b
            tr = self._trace.setdefault(g, [])
            tr.append(cw[k, :2].copy())
            if len(tr) > self.PATH_TRACE_MAX:
                del tr[0]
            back = None
            for m in range(len(tr) - 2, -1, -1):
                if float(np.linalg.norm(tr[-1] - tr[m])) >= self.PATH_NORMAL_M:
                    back = m
                    break
            if back is None:
                continue
            del tr[:back]
            n = self._chord_normal(tr[0], tr[-1], dw[k])
            if n is not None:
                out[k, :2] = cw[k, :2] - self.geom.guard_radius_m * n
                own[k] = True
        return out, cw, dw, own

    def _chord_normal(self, c0: np.ndarray, c1: np.ndarray, d_w: np.ndarray
                      ) -> np.ndarray | None:
        """The normal square to a guard centre's chord ``c0 -> c1``, on ``d_w``'s side,
        if it is ``PATH_NORMAL_MIN_DEG`` to ``PATH_NORMAL_MAX_DEG`` off ``d_w``."""
        t = c1 - c0
        ln = float(np.linalg.norm(t))
        if ln < 1e-9 or not np.any(d_w):
            return None
        n = np.array([-t[1], t[0]]) / ln
        cos_nd = float(n @ d_w)
        if cos_nd < 0.0:
            n, cos_nd = -n, -cos_nd
        return n if self._cos_max <= cos_nd <= self._cos_min else None

    def _own_normal_point(self, smp: _Sample, c_now: np.ndarray) -> np.ndarray:
        """A sample confirmed by its own guard, ``CONFIRM_M`` on: one put along the body
        axis (the guard's first ``PATH_NORMAL_M`` on a face, no path behind it yet) is put
        along the normal square to the guard centre's chord from it to now instead."""
        if smp.own or float(np.linalg.norm(c_now - smp.c)) < 0.5 * self.PATH_NORMAL_M:
            return smp.p
        n = self._chord_normal(smp.c, c_now, smp.d)
        if n is None:
            return smp.p
        p = smp.p.copy()
        p[:2] = smp.c - self.geom.guard_radius_m * n
        return p

    def _confirm_behind(self, idx: np.ndarray, w: np.ndarray, ahead_w: np.ndarray,
                        confirmed: list[np.ndarray]) -> None:
        """Confirm the held samples of a guard that another guard is touching the same
        line ``CONFIRM_M`` or more ahead of: the face goes on past them, so they are not
        a roll-off round its end (filter 1 guards the *end* of a face, which no guard
        behind a touching one is at).

        Why: after a concave corner the new face's trailing guard, the one in the
        corner, carries a light share of the press (0.2-0.3 N against the leading guard's
        1.1-1.5 N, the held yaw a degree off the wall) and flickers under the mapper's
        per-guard gate; its samples were dropped as a roll-off, and the first 17-22 cm
        of every wall after a room's corner went unmapped (room-0020: 4 corners, reach
        coverage 91.6 %). Only while the guard is off the face: touching, its own
        progress confirms it, along its own normal (``_own_normal_point``). "The same
        line": the other guard's contact point within
        ``SAME_LINE_M`` of the line along ``ahead_w`` through the sample, so a guard on
        the other side of a corridor, or on the next wall of a corner, vouches for
        nothing.
        """
        if not len(idx):
            return
        across = np.array([-ahead_w[1], ahead_w[0]])
        touching = {int(j) for j in idx}
        for g, lst in self._pending.items():
            if not lst or g in touching:      # touching: its own progress will tell
                continue
            keep = []
            for smp in lst:
                ok = False
                for j, q in zip(idx, w, strict=True):
                    if int(j) == g:
                        continue
                    d = q[:2] - smp.p[:2]
                    if float(d @ ahead_w) >= self.CONFIRM_M and \
                            abs(float(d @ across)) <= self.SAME_LINE_M:
                        ok = True
                        break
                if ok:
                    confirmed.append(smp.p)
                else:
                    keep.append(smp)
            lst[:] = keep

    def _s(self, p: np.ndarray) -> float:
        return float(p[:2] @ self._lam_w)

    def _slot_key(self, p: np.ndarray, grid: float) -> tuple:
        """A point's slot: 1 cm steps along the face's direction, in the family of
        directions lambda has turned to since the face began (``SLOT_TURN_DEG`` apart).

        On a straight face the family stays 0 and the slots are the face's own. On a
        curve the face's first direction stops measuring progress once the curve has
        turned 90 deg from it: a pillar's far side fell into the slots of its near side,
        whose means lay inside the pillar and whose later samples were dropped as
        published. A family's direction is within ``SLOT_TURN_DEG / 2`` of lambda, so its
        strips cross the curve where the guards are. (A place two guards pass in two
        families is two slots; the world grid keeps one of their means.)"""
        fam = self._slot_fam
        ref = rot_body_to_world(math.radians(fam * self.SLOT_TURN_DEG)) @ self._lam_w
        return (self._face, fam, int(math.floor(float(p[:2] @ ref) / grid)))

    def _add_to_face(self, confirmed: list[np.ndarray], out: list[np.ndarray]) -> None:
        """Confirmed points of the current face: keep its tail (and, while the previous
        corner is unresolved, its head) held; release the rest."""
        if not confirmed:
            return
        grid = self.cfg.grid_m
        if self._head_s is not None:      # past the corner cut behind: not this face's
            confirmed = [p for p in confirmed if self._s(p) >= self._head_s]
        self._face_pts += confirmed
        for p in confirmed:
            sp = self._s(p)
            q = _Pt(p, self._slot_key(p, grid))
            self._held.append(q)
            self._held_s.append(sp)
            self._line.add(p)
            acc = self._acc.setdefault(q.key, [np.zeros(3), 0])
            acc[0] += p
            acc[1] += 1
        if self._prev is not None:
            line = self._face_line()
            if line is not None:
                self._cut_corner(line, out)
        # the head is released once the face is long enough for the straight filter to
        # judge it: a guard rolling round the convex corner behind puts its first points
        # 4-6 mm off the new wall, which a filter that cannot judge yet would let through
        if self._prev is None and _can_judge(self._line):
            edge = self._line.smax - self.TAIL_M
            if self._held_s and min(self._held_s) <= edge:
                out += self._vouch([p for p, sp in zip(self._held, self._held_s,
                                                       strict=True) if sp <= edge])
                keep = [i for i, sp in enumerate(self._held_s) if sp > edge]
                self._held = [self._held[i] for i in keep]
                self._held_s = [self._held_s[i] for i in keep]

    def _vouch(self, pts: list[_Pt]) -> list[_Pt]:
        """The points of ``pts`` the face's straight line vouches for; the rest discarded."""
        kept = _straight_filter(pts, self._line, self._acc)
        if len(kept) < len(pts):
            ids = {id(q) for q in kept}
            self._discard([q for q in pts if id(q) not in ids])
        return kept

    def _discard(self, pts: list[_Pt]) -> None:
        """Samples that are not wall leave their slot's mean too: a slot straddling a
        corner cut would otherwise publish a mean pulled past the corner."""
        for q in pts:
            acc = self._acc.get(q.key)
            if acc is not None and acc[1] > 0:
                acc[0] -= q.p
                acc[1] -= 1

    def _face_line(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The current face's line once ``LINE_M`` of it is known and it is a line."""
        if self._line.span < self.LINE_M:
            return None
        fit = self._line.fit()
        return fit[0] if fit is not None and fit[1] <= 0.2 else None

    def _end_face(self, out: list[np.ndarray], confirmed: list[np.ndarray]) -> None:
        """The face ends: its held tail waits for the next face's line."""
        self._add_to_face(confirmed, out)
        if self._prev is not None and self._line.n == 0:
            # a face without a point of its own (lambda swung through a diagonal for a
            # tick or two at a convex corner): the corner behind is still the next face's
            self._held, self._held_s, self._face_pts = [], [], []
            self._line = RunningLine()
            return
        if self._prev is not None:            # two corners in a row unresolved: let go
            out += self._prev[2]
            self._prev = None
        line = self._face_line()
        if line is not None and self._held:
            self._prev = (line, self._lam_w, self._vouch(self._held))
        else:
            out += self._vouch(self._held)
        self._held, self._held_s, self._face_pts = [], [], []
        self._line = RunningLine()

    def _cut_corner(self, line: tuple[np.ndarray, np.ndarray], out: list[np.ndarray]) -> None:
        """Both lines known: cut the old tail and the new head at their intersection."""
        old_line, old_lam, old_tail = self._prev
        self._prev = None
        e = _intersect(old_line, line)
        if e is None:
            out += old_tail
            return
        self._corners.append(e)
        s_e_old = float(e @ old_lam)
        beyond = [float(q.p[:2] @ old_lam) > s_e_old + self.EDGE_MARGIN_M for q in old_tail]
        out += [q for q, b in zip(old_tail, beyond, strict=True) if not b]
        self._discard([q for q, b in zip(old_tail, beyond, strict=True) if b])
        s_e_new = float(e @ self._lam_w)
        self._head_s = s_e_new - self.EDGE_MARGIN_M
        self._keep_held([sp >= self._head_s for sp in self._held_s])
        self._face_pts = [p for p in self._face_pts if self._s(p) >= self._head_s]
        self._line = RunningLine(self._lam_w)
        for p in self._face_pts:
            self._line.add(p)

    def _bound_by_known_corners(self) -> None:
        """A mission that ends on a face mapped before (a loop closed a little past its
        start) leaves the face's tail with no next face to cut it at, and a guard rolling
        round the corner ahead puts its last points beyond it (on box under PX4, one 14 mm
        past: 1.4 % of the box's short side). That corner was cut before, on this face's
        line: the tail ends there too. A corner less than ``LINE_M`` into the face is the
        one it began at, and bounds nothing ahead."""
        line = self._face_line()
        if line is None or not self._held or self._lam_w is None:
            return
        for e in self._corners:
            if _off_line_m(e[None, :], line)[0] > CORNER_ON_LINE_M:
                continue
            s_e = float(e @ self._lam_w)
            if s_e < self._line.smin + self.LINE_M:
                continue
            self._keep_held([sp <= s_e + self.EDGE_MARGIN_M for sp in self._held_s])

    def _keep_held(self, keep: list[bool]) -> None:
        """Keep the held points ``keep`` marks; the others are past a corner: discarded."""
        self._discard([q for q, k in zip(self._held, keep, strict=True) if not k])
        self._held = [q for q, k in zip(self._held, keep, strict=True) if k]
        self._held_s = [sp for sp, k in zip(self._held_s, keep, strict=True) if k]

    def flush(self) -> np.ndarray:
        """Release every held point (end of the mission)."""
        out: list = []
        pending = [q.p for lst in self._pending.values() for q in lst]
        self._pending, self._off_xy = {}, {}
        self._add_to_face(pending, out)
        self._bound_by_known_corners()
        if self._prev is not None:
            out += self._prev[2]
            self._prev = None
        out += self._vouch(self._held)
        self._held, self._held_s = [], []
        return self._dedup(out)

    def _cell(self, p: np.ndarray) -> tuple[int, int]:
        grid = self.cfg.grid_m
        return int(math.floor(p[0] / grid)), int(math.floor(p[1] / grid))

    def _dedup(self, pts: list) -> np.ndarray:
        """One point per 1 cm of face: the mean of the confirmed samples of that slot (a
        guard passes it in several ticks, so the map's noise is below a sample's), and at
        most one per world grid cell (faces met again, e.g. closing a loop, add nothing).

        Slots run along the face, not on the world grid, so a wall lying on a grid line
        is not split across the line into two half-biased rows of points."""
        out = []
        for x in pts:
            if isinstance(x, _Pt):
                if x.key in self._slots:
                    continue
                self._slots.add(x.key)
                acc = self._acc.pop(x.key, None)
                p = acc[0] / acc[1] if acc is not None and acc[1] else x.p
            else:
                p = x
            cell = self._cell(p)
            if cell not in self.cells:
                self.cells.add(cell)
                out.append(p)
        return np.asarray(out).reshape(-1, 3)


def _block_points(n: int, size: tuple[float, float, float], rng: np.random.Generator
                  ) -> np.ndarray:
    """n points uniformly inside a box (length along local x, thickness y, height z)."""
    return (rng.random((n, 3)) - 0.5) * np.asarray(size)


class BlockMapper:
    """The thesis' Algorithm 4: blocks of points on the wall the vehicle presses on.

    What the thesis leaves open, or says differently from its box and corner figures, and
    what is done here (the figures of real flights win):

    * **Where an obstacle block lies.** The text: "added ... in the direction of the
      obstacle at an offset of 0.21 m" (the CAD bounding box's edge, Figure 14). A block
      *centred* there straddles the wall and makes every side of a box 8 cm (a block's
      thickness) too long, where the thesis measured its box from the map to +0.9 % and
      +1.9 %. So the block's wall-side face is on the bounding-box edge, and the block
      (0.25 x 0.08 x 0.5 m, 10,000 points) lies behind the wall, oriented on the body axes.
    * **How often.** The mapping node runs at 30 Hz (``rate_hz``; chapter 5); a block is
      added when the vehicle has moved a block length along the wall since the last one, so
      the map is the continuous band of Figure 22 and grows with wall length.
    * **When.** Only while the obstacle is where C_n says (the force along C_n is at least
      half of it) and the vehicle holds its heading on the wall (C_n in the world steady to
      ``SETTLE_DEG`` over ``SETTLE_S``): while Tactile Turning yaws round a corner the body's
      C_n sweeps the world, and blocks stamped along it stick out diagonally.
    * **Corner blocks.** The text inserts the 30,000-point right-angled block 0.417 m along
      the bisector of the two C_n when lambda changes, i.e. wherever the vehicle happens to
      be mid-turn; the figures show it *on* the corner, its arms along both faces. So lambda
      is compared in the world frame (a Tactile Turn keeps the body's lambda and turns the
      world's), the corner is the intersection of the old face's line and the new one's
      (each the bounding-box edge in front of the vehicle, averaged over the face), and the
      L (two bars 1.5 block lengths long, 0.08 m thick behind the faces) has its vertex
      there. The last obstacle block of a face is held until the corner is known and cut
      at it, and the new face's blocks start at it, so no block reaches past a corner.
    """

    BLOCK = (0.25, 0.08, 0.5)      # length along the wall, thickness along C_n, height
    OFFSET_M = 0.21                # CG to the bounding-box edge along C_n (Figure 14)
    CORNER_ARM = 1.5               # corner-block arm length, in block lengths
    SETTLE_DEG = 3.0
    SETTLE_S = 0.5
    FACE_DEG = 10.0                # a block is laid only this close to the face's normal
    CORNER_DEG = 45.0              # a new face: its normal this far from the old one

    def __init__(self, geom: VehicleGeometry, cfg: MappingConfig, seed: int = 0,
                 control_rate_hz: float = 50.0):
        self.cfg = cfg
        rng = np.random.default_rng(seed)
        # local frame of a block: x along the wall, y from the wall into the obstacle, z up
        self.block = _block_points(cfg.block_points, self.BLOCK, rng)
        self.block[:, 1] += self.BLOCK[1] / 2
        n_half = cfg.corner_block_points // 2
        arm = self.CORNER_ARM * self.BLOCK[0]
        self._bar_a = _block_points(n_half, (arm, self.BLOCK[1], self.BLOCK[2]), rng)
        self._bar_b = _block_points(cfg.corner_block_points - n_half,
                                    (arm, self.BLOCK[1], self.BLOCK[2]), rng)
        for bar in (self._bar_a, self._bar_b):
            bar[:, 0] += arm / 2           # 0..arm along the wall from the corner
            bar[:, 1] += self.BLOCK[1] / 2
        self._tick_s = 1.0 / control_rate_hz
        self._phase_s = 0.0
        self._recent: list[float] = []     # world angle of C_n at the last updates
        self._face: tuple[np.ndarray, np.ndarray] | None = None   # (normal, along), world
        self._face_c: list[float] = []     # wall offsets along the normal (for its line)
        self._face_lo: float | None = None  # blocks start here along the face (a corner)
        self._held: np.ndarray | None = None    # last block, waiting for the face's end
        self.last_xy: np.ndarray | None = None

    def flush(self) -> np.ndarray:
        """The last block of the last face (no corner came to cut it)."""
        out = self._held if self._held is not None else np.zeros((0, 3))
        self._held = None
        return out

    def _due(self) -> bool:
        """The 30 Hz mapping node, fed at the control rate."""
        self._phase_s += self._tick_s
        period = 1.0 / self.cfg.rate_hz
        if self._phase_s + 1e-9 < period:
            return False
        self._phase_s -= period
        return True

    def update(self, *, pos_enu_m, yaw_rad, f_body_n, guard_f_body_n, bend_rad,
               contact_normal_body=None, corner=False, prev_contact_normal_body=None,
               move_dir_body=None, face_id=None, guard_normal_body=None) -> np.ndarray:
        if not self._due() or contact_normal_body is None or move_dir_body is None:
            return np.zeros((0, 3))
        cn_b = np.asarray(contact_normal_body, float)
        f_b = np.asarray(f_body_n, float)
        if -float(f_b @ cn_b) < 0.5 * float(np.linalg.norm(f_b)):
            self._recent = []              # the obstacle is not on the C_n side
            return np.zeros((0, 3))
        pos = np.asarray(pos_enu_m, float).copy()
        if self.cfg.height_m != 0.0:
            pos[2] = self.cfg.height_m
        c, s = math.cos(yaw_rad), math.sin(yaw_rad)
        rot = np.array([[c, -s], [s, c]])
        n_w = rot @ cn_b
        u_w = rot @ np.asarray(move_dir_body, float)
        ang = math.atan2(n_w[1], n_w[0])
        self._recent.append(ang)
        n_keep = max(2, round(self.SETTLE_S * self.cfg.rate_hz))
        self._recent = self._recent[-n_keep:]
        spread = max(abs(angle_diff(a, ang)) for a in self._recent)
        if len(self._recent) < n_keep or spread > math.radians(self.SETTLE_DEG):
            return np.zeros((0, 3))
        wall = pos[:2] + self.OFFSET_M * n_w
        out: list[np.ndarray] = []
        if self._face is None:
            self._face = (n_w, u_w)
        else:
            dev = math.degrees(abs(angle_diff(
                ang, math.atan2(self._face[0][1], self._face[0][0]))))
            if dev > self.CORNER_DEG:
                out += self._corner(n_w, u_w, wall, pos[2])
            elif dev > self.FACE_DEG:
                return np.zeros((0, 3))
        n0, u0 = self._face
        self._face_c.append(float(wall @ n0))
        s_now = float(pos[:2] @ u0)
        if self.last_xy is not None and abs(s_now - float(self.last_xy @ u0)) < self.BLOCK[0]:
            return np.vstack(out) if out else np.zeros((0, 3))
        self.last_xy = pos[:2].copy()
        # the block: the wall's direction along the body axis across C_n, lambda's sense
        along_b = np.array([-cn_b[1], cn_b[0]])
        if float(along_b @ np.asarray(move_dir_body, float)) < 0:
            along_b = -along_b
        pts = self.block
        body = pts[:, :1] * along_b[None, :] + (self.OFFSET_M + pts[:, 1:2]) * cn_b[None, :]
        blk = _to_world(pos, yaw_rad, np.hstack([body, pts[:, 2:3]]))
        if self._face_lo is not None:
            blk = blk[blk[:, :2] @ u0 >= self._face_lo]
        if self._held is not None:
            out.append(self._held)
        self._held = blk
        return np.vstack(out) if out else np.zeros((0, 3))

    def _corner(self, n1: np.ndarray, u1: np.ndarray, wall1: np.ndarray, z: float
                ) -> list[np.ndarray]:
        """lambda turned in the world: the L on the two faces' corner; a new face."""
        n0, u0 = self._face
        c0 = float(np.mean(self._face_c)) if self._face_c else None
        out: list[np.ndarray] = []
        m = np.array([n0, n1])
        if c0 is not None and abs(np.linalg.det(m)) > 0.3:
            e = np.linalg.solve(m, np.array([c0, float(wall1 @ n1)]))
            if self._held is not None:
                out.append(self._held[self._held[:, :2] @ u0 <= float(e @ u0)])
                self._held = None
            t = self.BLOCK[1]
            # a concave corner (the new face ahead) leaves the L's outer square open:
            # the old bar runs on through it, behind the new face
            ext = t if float(n1 @ u0) > 0.5 else 0.0
            a = self._bar_a.copy()
            a[:, 0] = a[:, 0] * (self.CORNER_ARM * self.BLOCK[0] + ext) / (
                self.CORNER_ARM * self.BLOCK[0]) - ext
            xy_a = e + (-a[:, :1]) * u0[None, :] + a[:, 1:2] * n0[None, :]
            b = self._bar_b
            xy_b = e + b[:, :1] * u1[None, :] + b[:, 1:2] * n1[None, :]
            for xy, bar in ((xy_a, a), (xy_b, b)):
                out.append(np.hstack([xy, (z + bar[:, 2])[:, None]]))
            self._face_lo = float(e @ u1) + self.CORNER_ARM * self.BLOCK[0]
            self.last_xy = None
        elif self._held is not None:
            out.append(self._held)
            self._held = None
            self._face_lo = None
        self._face = (n1, u1)
        self._face_c = []
        return out


def make_mapper(geom: VehicleGeometry, cfg: MappingConfig, control_rate_hz: float = 50.0,
                along_face: bool = False) -> ContactMapper | BlockMapper:
    """The profile's mapper; ``control_rate_hz`` is how often the core calls it;
    ``along_face``: the contact mapper's progress along the face's own direction (for a
    state machine whose lambda turns within a face: continuous normal mode)."""
    if cfg.mapper == "block":
        return BlockMapper(geom, cfg, control_rate_hz=control_rate_hz)
    return ContactMapper(geom, cfg, along_face=along_face)
