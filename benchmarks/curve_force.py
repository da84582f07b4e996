"""Contact force held along a curved wall: issue 9's 1.25 N, RMS error <= 0.3 N on r = 0.5 m.

Flies a lone pillar of radius ``--radius`` (a circle obstacle 1.2 m ahead of the start) in
lock-step, as ``snamd sim`` does, for each seed, and prints from the trajectory the true
contact force's magnitude (the simulator's, not the estimate) over the traversal ticks:
its mean and its RMS error against ``thresholds.f_des_n``. The first ``SETTLE_S`` after
each entry into Tactile Traversal are left out (the push builds up after a touch or a
pivot; that is the contact's onset, not holding it). Also printed: the share of the flight
spent in Traversal (the rest is the approach, the pivots and the overlap) and the end
reason. ``--config`` lays a YAML over the profile (``control: {normal_mode: continuous}``
compares the normal modes).

Usage: .venv/bin/python benchmarks/curve_force.py [--radius 0.5] [--seeds 0-1]
       [--profile snamd] [--config FILE] [--max-time 120]
"""

from __future__ import annotations

import argparse
import csv
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
for _p in (ROOT, ROOT / "benchmarks"):   # run as a script from anywhere
    if str(_p) not in sys.path:
        sys.path.insert(0, str(_p))

SETTLE_S = 1.0
TARGET_RMS_N = 0.3


def held_force(traj_csv: Path, f_des_n: float) -> dict[str, float]:
    """Mean and RMS error of |f_true| over settled traversal ticks, and the traversal share."""
    with traj_csv.open() as fh:
        rows = list(csv.DictReader(fh))
    t = np.array([float(r["t_s"]) for r in rows])
    trav = np.array([r["state_name"] == "TACTILE_TRAVERSAL" for r in rows])
    f = np.array([[float(r["f_true_x_body_n"]), float(r["f_true_y_body_n"])] for r in rows])
    entered = np.r_[trav[:1], trav[1:] & ~trav[:-1]]
    since = np.full(len(t), -np.inf)
    last = -np.inf
    for i in range(len(t)):
        if entered[i]:
            last = t[i]
        since[i] = t[i] - last
    ok = trav & (since >= SETTLE_S)
    mag = np.linalg.norm(f[ok], axis=1)
    return {"ticks": float(ok.sum()), "traversal_share": float(trav.mean()) if len(t) else 0.0,
            "mean_n": float(mag.mean()) if len(mag) else float("nan"),
            "rms_err_n": float(np.sqrt(np.mean((mag - f_des_n) ** 2))) if len(mag)
            else float("nan")}


def fly_pillar(radius_m: float, seed: int, cfg, max_time_s: float = 120.0) -> dict:
    """Fly the pillar once; the held force (:func:`held_force`) and the end reason."""
    from sim_bridge.mission import run_sim
    from sim_bridge.worlds import world_from_dict

    world = world_from_dict({"name": f"pillar_r{radius_m:g}", "start": [0.0, 0.0, 0.0],
                             "obstacles": [{"name": "pillar", "circle": {
                                 "center": [0.7 + radius_m, 0.0], "radius": radius_m}}]})
    with tempfile.TemporaryDirectory(prefix="curve_force_") as tmp:
        res = run_sim(world, cfg, tmp, seed=seed, max_time_s=max_time_s,
                      write_png=False, record=False)
        h = held_force(Path(tmp) / "trajectory.csv", cfg.thresholds.f_des_n)
    h["end_reason"] = res.metrics["end_reason"]
    return h


def main(argv: list[str] | None = None) -> int:
    from compare_thesis import parse_seeds

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--radius", type=float, default=0.5, help="pillar radius, m")
    ap.add_argument("--seeds", type=parse_seeds, default=[0, 1])
    ap.add_argument("--profile", choices=("snamd", "thesis"), default="snamd")
    ap.add_argument("--config", default=None, help="a YAML laid over the profile")
    ap.add_argument("--max-time", type=float, default=120.0)
    args = ap.parse_args(argv)

    from snamd.config import load_config

    cfg = load_config(args.config, args.profile)
    print(f"pillar r = {args.radius:g} m, profile {args.profile}"
          f"{', config ' + args.config if args.config else ''}; f_des {cfg.thresholds.f_des_n:g}"
          f" N, target RMS error <= {TARGET_RMS_N:g} N")
    for seed in args.seeds:
        h = fly_pillar(args.radius, seed, cfg, args.max_time)
        print(f"  seed {seed}: {h['end_reason']:12s} "
              f"traversal {100 * h['traversal_share']:4.1f} % of the flight, "
              f"{int(h['ticks'])} settled ticks: mean {h['mean_n']:.3f} N, "
              f"RMS error {h['rms_err_n']:.3f} N")
    return 0


if __name__ == "__main__":
    sys.exit(main())
