"""Top-view plot of a mission: true obstacles (simulation only), trajectory by state, map.

matplotlib is imported inside :func:`plot_mission` (the Agg canvas, no pyplot, no screen
needed), so importing this module is cheap and works without matplotlib installed.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from snamd.types import State

MAX_MAP_POINTS_PLOTTED = 200_000
MAX_TRAJ_POINTS_PLOTTED = 200_000

# one colour per state (colour-blind-friendly tab palette); map points are crimson dots
STATE_COLOURS: dict[int, str] = {
    State.IDLE: "#7f7f7f",
    State.EXPLORATION: "#1f77b4",
    State.TACTILE_TURNING: "#ff7f0e",
    State.TACTILE_TRAVERSAL: "#2ca02c",
    State.RECOVER: "#9467bd",
    State.DONE: "#000000",
    State.RETURN: "#7f7f7f",
}
_UNKNOWN_STATE_COLOUR = "#bcbd22"
MAP_COLOUR = "#d62728"
OBSTACLE_FACE = "#d9d9d9"
OBSTACLE_EDGE = "#333333"


def _state_name(v: int) -> str:
    try:
        return State(v).name.replace("_", " ").title()
    except ValueError:
        return f"state {v}"


def _wall_outline(a: np.ndarray, b: np.ndarray, th: float) -> np.ndarray | None:
    d = b - a
    L = float(np.hypot(*d))
    if L <= 0:
        return None
    n = np.array([-d[1], d[0]]) / L * th / 2
    return np.array([a + n, b + n, b - n, a - n])


def plot_mission(path_png: str | Path, *, map_points_xyz: Any, traj_t_s: Any, traj_xy_m: Any,
                 traj_state: Any, world: Any = None, title: str = "") -> Path:
    """Write a top-view PNG of a mission and return its path.

    ``map_points_xyz`` (N, 3) or (N, 2) world-frame metres (subsampled to at most 200k for
    drawing); ``traj_t_s`` (T,), ``traj_xy_m`` (T, 2), ``traj_state`` (T,) ints of
    :class:`~snamd.types.State` (segment i is coloured by the state at sample i).
    ``world`` is a simulated world (``sim_bridge.worlds.World``: its ``obstacles`` each say
    their ``kind``, polygon, wall or circle) or None (a real flight: trajectory and map only).
    """
    # Figure + the Agg canvas directly: no pyplot, no global backend switch, no screen
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.collections import LineCollection
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle as CirclePatch
    from matplotlib.patches import Patch
    from matplotlib.patches import Polygon as PolygonPatch
    from matplotlib.ticker import MultipleLocator

    path_png = Path(path_png)
    mp = np.asarray(map_points_xyz, float)
    mp = mp.reshape(-1, mp.shape[-1]) if mp.ndim > 1 and mp.size else mp.reshape(0, 3)
    mp = mp[:, :2]
    mp = mp[np.all(np.isfinite(mp), axis=1)]
    n_map = len(mp)
    if n_map > MAX_MAP_POINTS_PLOTTED:
        sel = np.random.default_rng(0).choice(n_map, MAX_MAP_POINTS_PLOTTED, replace=False)
        mp = mp[np.sort(sel)]

    t = np.asarray(traj_t_s, float).reshape(-1)
    xy = np.asarray(traj_xy_m, float).reshape(-1, 2) if np.size(traj_xy_m) else np.zeros((0, 2))
    st = np.asarray(traj_state).reshape(-1).astype(int) if np.size(traj_state) else \
        np.zeros(0, int)
    T = min(len(xy), len(st)) if len(st) else len(xy)
    xy = xy[:T]
    st = st[:T] if len(st) else np.full(T, int(State.IDLE))
    t = t[:T] if len(t) >= T else np.full(T, np.nan)
    ok = np.all(np.isfinite(xy), axis=1)
    xy, st, t = xy[ok], st[ok], t[ok]
    if len(xy) > MAX_TRAJ_POINTS_PLOTTED:
        step = int(math.ceil(len(xy) / MAX_TRAJ_POINTS_PLOTTED))
        keep = np.zeros(len(xy), bool)
        keep[::step] = True
        keep[1:] |= st[1:] != st[:-1]          # never lose a state change
        keep[-1] = True
        xy, st, t = xy[keep], st[keep], t[keep]

    fig = Figure(figsize=(9.0, 7.0), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    handles: list[Any] = []
    extent: list[np.ndarray] = []

    # ---- true obstacles
    if world is not None:
        drew = {"solid": False, "wall": False}
        for k, ob in enumerate(world.obstacles):
            label = ob.name or f"obstacle{k}"
            if ob.kind == "polygon":
                v = np.asarray(ob.vertices_m, float)
                ax.add_patch(PolygonPatch(v, closed=True, facecolor=OBSTACLE_FACE,
                                          edgecolor=OBSTACLE_EDGE, linewidth=1.2, zorder=1))
                extent.append(v)
                anchor = v.mean(0)
                drew["solid"] = True
            elif ob.kind == "wall":
                p = np.asarray(ob.points_m, float)
                for a, b in zip(p[:-1], p[1:], strict=True):
                    quad = _wall_outline(a, b, ob.thickness_m)
                    if quad is not None:
                        ax.add_patch(PolygonPatch(quad, closed=True, facecolor=OBSTACLE_EDGE,
                                                  edgecolor=OBSTACLE_EDGE, linewidth=0.8,
                                                  zorder=2))
                # centre line at a minimum visible width, round joins at the corners
                ax.plot(p[:, 0], p[:, 1], color=OBSTACLE_EDGE, linewidth=2.5,
                        solid_joinstyle="round", solid_capstyle="butt", zorder=2)
                extent.append(p)
                mid = len(p) // 2
                anchor = (p[mid - 1] + p[mid]) / 2 if len(p) > 1 else p[0]
                drew["wall"] = True
            elif ob.kind == "circle":
                c = np.asarray(ob.center_m, float)
                ax.add_patch(CirclePatch(c, ob.radius_m, facecolor=OBSTACLE_FACE,
                                         edgecolor=OBSTACLE_EDGE, linewidth=1.2, zorder=1))
                extent.append(np.array([c - ob.radius_m, c + ob.radius_m]))
                anchor = c
                drew["solid"] = True
            else:
                continue
            off = (0, 6) if ob.kind == "wall" else (0, 0)   # keep wall labels off the wall
            ax.annotate(label, anchor, xytext=off, textcoords="offset points", fontsize=8,
                        color="#555555", ha="center",
                        va="bottom" if ob.kind == "wall" else "center", zorder=3)
        if drew["solid"]:
            handles.append(Patch(facecolor=OBSTACLE_FACE, edgecolor=OBSTACLE_EDGE,
                                 label="true obstacle"))
        if drew["wall"]:
            handles.append(Line2D([], [], color=OBSTACLE_EDGE, linewidth=2.5,
                                  label="true wall"))

    # ---- map points
    if len(mp):
        ax.plot(mp[:, 0], mp[:, 1], linestyle="none", marker=".", markersize=2.0,
                color=MAP_COLOUR, alpha=0.6, markeredgewidth=0, zorder=4, rasterized=True)
        handles.append(Line2D([], [], linestyle="none", marker=".", markersize=8,
                              color=MAP_COLOUR, label=f"map points ({n_map:,})"))
        extent.append(np.array([mp.min(0), mp.max(0)]))

    # ---- trajectory coloured by state
    if len(xy):
        extent.append(xy)
        if len(xy) > 1:
            segs = np.stack([xy[:-1], xy[1:]], axis=1)
            cols = [STATE_COLOURS.get(int(s), _UNKNOWN_STATE_COLOUR) for s in st[:-1]]
            ax.add_collection(LineCollection(segs, colors=cols, linewidths=1.8, zorder=5,
                                             capstyle="round", joinstyle="round"))
        for s in sorted(set(st.tolist())):
            handles.append(Line2D([], [], color=STATE_COLOURS.get(s, _UNKNOWN_STATE_COLOUR),
                                  linewidth=2.5, label=_state_name(s)))
        t0 = f" (t = {t[0]:.1f} s)" if np.isfinite(t[0]) else ""
        t1 = f" (t = {t[-1]:.1f} s)" if np.isfinite(t[-1]) else ""
        ax.plot(*xy[0], marker="o", markersize=9, markerfacecolor="white",
                markeredgecolor="black", markeredgewidth=1.8, linestyle="none", zorder=6)
        ax.plot(*xy[-1], marker="X", markersize=9, color="black", linestyle="none", zorder=6)
        handles.append(Line2D([], [], marker="o", markersize=9, markerfacecolor="white",
                              markeredgecolor="black", linestyle="none", label="start" + t0))
        handles.append(Line2D([], [], marker="X", markersize=9, color="black",
                              linestyle="none", label="end" + t1))
    elif world is not None:
        ax.plot(*world.start_xy_m, marker="o", markersize=9, markerfacecolor="white",
                markeredgecolor="black", linestyle="none", zorder=6)
        handles.append(Line2D([], [], marker="o", markersize=9, markerfacecolor="white",
                              markeredgecolor="black", linestyle="none", label="start"))

    # ---- axes: equal aspect, a metre grid, margins
    if extent:
        allp = np.concatenate([e.reshape(-1, 2) for e in extent], axis=0)
        lo, hi = allp.min(0), allp.max(0)
    else:
        lo, hi = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    span = float(max(hi[0] - lo[0], hi[1] - lo[1], 1.0))
    pad = 0.08 * span + 0.1
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(lo[1] - pad, hi[1] + pad)
    ax.set_aspect("equal", adjustable="box")
    major = 1.0 if span <= 15 else 5.0 * math.ceil(span / 75)
    ax.xaxis.set_major_locator(MultipleLocator(major))
    ax.yaxis.set_major_locator(MultipleLocator(major))
    if span <= 6:
        ax.xaxis.set_minor_locator(MultipleLocator(major / 4))
        ax.yaxis.set_minor_locator(MultipleLocator(major / 4))
    ax.grid(True, which="major", color="#b0b0b0", linewidth=0.8, zorder=0)
    ax.grid(True, which="minor", color="#e6e6e6", linewidth=0.5, zorder=0)
    ax.set_axisbelow(True)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    if title:
        ax.set_title(title)
    if handles:
        ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.02, 1.0),
                  borderaxespad=0.0, fontsize=9, frameon=False)
    path_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path_png, format="png", bbox_inches="tight")
    return path_png
