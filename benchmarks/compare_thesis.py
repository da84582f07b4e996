"""SNAM as the thesis flew it (profile thesis) against snamd's (profile snamd), in every
bundled world of the lock-step simulator.

Each bundled world is flown with both profiles over ``--seeds`` (default ten, 0-9;
``--other-seeds`` for the worlds other than the box) to the
profile's own end (loop closure - the thesis profile's documented stop rule, the thesis'
"terminated upon reaching back to the initial point of contact" - a give-up, or
``mission.max_time_s``, 600 s). The empty world is flown for 60 s only, to report false
contacts (Exploration left without an obstacle). The missions run in a pool of two worker
processes; their output folders go to a temporary folder (``--keep DIR`` keeps them: the
thesis profile's BlockMapper writes several MB per mission).

The table (printed, and written as markdown to ``--out``) has one row per world and
profile (each figure the range over the seeds: min..max), plus the thesis' own published
figures for the box (chapter 4.5: 1.231 x 1.019
m for 1.22 x 1.0, 96.72 % area accuracy, 0.0134 MB/s) as a reference row. Coverage,
precision (map points within 5 cm of a true surface) and mean error are from
sim_bridge.metrics; dimensions and area accuracy are for the rectangular obstacles (the
minimum-area rectangle of the points assigned to each); contact latency is first true
touch -> first Tactile Traversal.

Usage: .venv/bin/python benchmarks/compare_thesis.py [--seeds 0-9]
       [--out benchmarks/results/compare_thesis.md] [--max-time S] [--keep DIR]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import shlex
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from world_suite import git_version  # benchmarks/ is on the path of a script run from it

from sim_bridge.worlds import bundled_worlds

ROOT = Path(__file__).resolve().parents[1]

PROFILES = ("thesis", "snamd")
EMPTY_WORLD = "empty"
EMPTY_TIME_S = 60.0
WORKERS = 2
DEFAULT_OUT = ROOT / "benchmarks" / "results" / "compare_thesis.md"

# Thesis chapter 4.5 (box 1.22 x 1.0 m): the published figures
THESIS_BOX = {
    "world": "box", "profile": "thesis, published (ch. 4.5)", "end_reason": "by hand",
    "loop_closed": None, "flight_time_s": 82.0, "coverage": None, "precision": None,
    "mean_error_m": None,
    "boxes": [{"name": "box", "map_dims_m": [1.231, 1.019], "true_dims_m": [1.22, 1.0],
               "area_accuracy": 0.9672}],
    "bytes_per_s": 13400.0, "contact_latency_s": None, "notes": "real flight",
}

COLUMNS = ("world", "profile", "end reason", "loop closed", "flight time [s]", "coverage",
           "precision", "mean error [mm]", "dimensions vs true [m]", "area accuracy",
           "bytes/s", "contact latency [s]", "notes")


def fly(job: tuple[str, str, int, float | None, str, str | None]) -> dict[str, Any]:
    """One mission (in a worker); returns the row's figures."""
    world_name, profile, seed, max_time_s, out_root, config = job
    from sim_bridge.mission import run_sim
    from sim_bridge.worlds import load_world
    from snamd.config import load_config
    from snamd.types import State

    t0 = time.perf_counter()
    out = Path(out_root) / f"{world_name}_{profile}"
    cfg = load_config(config if profile == "snamd" else None, profile)
    res = run_sim(load_world(world_name), cfg, out, seed=seed,
                  max_time_s=max_time_s, write_png=False, record=False)
    wall = time.perf_counter() - t0
    m = res.metrics
    mm = m["map"]
    # contacts the core believed in: entries from Exploration into a tactile state
    states = res.log.state
    tactile = {int(State.TACTILE_TURNING), int(State.TACTILE_TRAVERSAL)}
    entries = [res.log.t[i] for i in range(1, len(states))
               if states[i] in tactile and states[i - 1] == int(State.EXPLORATION)]
    if world_name == EMPTY_WORLD:
        notes = f"false contacts: {len(entries)}"
        if entries:
            notes += f" (first at {entries[0]:.1f} s)"
        notes += f"; {mm['points']} map points"
    else:
        notes = f"recoveries: {m.get('recoveries', 0)}; {mm['points']} pts"
    return {
        "world": world_name, "profile": profile, "end_reason": m["end_reason"],
        "loop_closed": m["loop_closed"], "flight_time_s": m["flight_time_s"],
        "coverage": mm["coverage"], "precision": mm["precision"],
        "mean_error_m": mm["mean_error_m"], "boxes": mm["boxes"],
        "bytes_per_s": mm["bytes_per_s"], "contact_latency_s": m["contact_latency_s"],
        "notes": notes, "wall_s": wall, "seed": seed, "recoveries": m.get("recoveries", 0),
        "points": mm["points"], "false_contacts": len(entries),
    }


def _span(vals: list[float | None], fmt: Any) -> str:
    """min..max of the values that exist (one value: itself); '-' if none."""
    v = [x for x in vals if x is not None]
    if not v:
        return "-"
    lo, hi = fmt(min(v)), fmt(max(v))
    return lo if lo == hi else f"{lo}..{hi}"


def aggregate_cells(rs: list[dict[str, Any]]) -> list[str]:
    """One table row over the seeds of one world and profile."""
    r0 = rs[0]
    ends: dict[str, int] = {}
    for r in rs:
        ends[str(r["end_reason"])] = ends.get(str(r["end_reason"]), 0) + 1
    end = ", ".join(f"{k} {n}/{len(rs)}" for k, n in sorted(ends.items()))
    loops = sum(1 for r in rs if r["loop_closed"])
    dims, accs = [], []
    for i, b in enumerate(r0["boxes"]):
        t = b["true_dims_m"]
        got = [r["boxes"][i].get("map_dims_m") for r in rs]
        label = f"{b['name']} " if len(r0["boxes"]) > 1 else ""
        long_ = _span([g[0] if g else None for g in got], lambda x: f"{x:.3f}")
        short = _span([g[1] if g else None for g in got], lambda x: f"{x:.3f}")
        dims.append(f"{label}{long_} x {short} vs {t[0]:.3f} x {t[1]:.3f}")
        accs.append(label + _span([r["boxes"][i].get("area_accuracy") for r in rs],
                                  lambda x: f"{100 * x:.2f} %"))
    me = [None if r["mean_error_m"] is None else 1000 * r["mean_error_m"] for r in rs]
    notes = r0["notes"] if r0["world"] == EMPTY_WORLD else \
        "recoveries: " + _span([float(r["recoveries"]) for r in rs], lambda x: f"{x:.0f}") \
        + "; points: " + _span([float(r["points"]) for r in rs], lambda x: f"{x:,.0f}")
    if r0["world"] == EMPTY_WORLD:
        notes = "false contacts: " + _span([float(r["false_contacts"]) for r in rs],
                                           lambda x: f"{x:.0f}")
    return [
        r0["world"], r0["profile"], end, f"{loops}/{len(rs)}",
        _span([r["flight_time_s"] for r in rs], lambda x: f"{x:.1f}"),
        _span([r["coverage"] for r in rs], lambda x: f"{100 * x:.1f} %"),
        _span([r["precision"] for r in rs], lambda x: f"{100 * x:.1f} %"),
        _span(me, lambda x: f"{x:.1f}"),
        "; ".join(dims) or "-", "; ".join(accs) or "-",
        _span([r["bytes_per_s"] for r in rs], lambda x: f"{x:,.0f}"),
        _span([r["contact_latency_s"] for r in rs], lambda x: f"{x:.2f}"),
        notes,
    ]


def _pct(x: float | None, nd: int = 1) -> str:
    return "-" if x is None else f"{100 * x:.{nd}f} %"


def _num(x: float | None, fmt: str) -> str:
    return "-" if x is None else format(x, fmt)


def _dims(boxes: list[dict[str, Any]]) -> tuple[str, str]:
    if not boxes:
        return "-", "-"
    dims, acc = [], []
    for b in boxes:
        t = b["true_dims_m"]
        md = b.get("map_dims_m")
        got = f"{md[0]:.3f} x {md[1]:.3f}" if md else "-"
        label = f"{b['name']} " if len(boxes) > 1 else ""
        dims.append(f"{label}{got} vs {t[0]:.3f} x {t[1]:.3f}")
        acc.append(f"{label}{_pct(b.get('area_accuracy'), 2)}")
    return "; ".join(dims), "; ".join(acc)


def row_cells(r: dict[str, Any]) -> list[str]:
    dims, acc = _dims(r["boxes"])
    lc = r["loop_closed"]
    return [
        r["world"], r["profile"], str(r["end_reason"] or "-"),
        "-" if lc is None else ("yes" if lc else "no"),
        _num(r["flight_time_s"], ".0f"), _pct(r["coverage"]), _pct(r["precision"]),
        "-" if r["mean_error_m"] is None else f"{1000 * r['mean_error_m']:.1f}",
        dims, acc, _num(r["bytes_per_s"], ",.0f"), _num(r["contact_latency_s"], ".2f"),
        r["notes"],
    ]


def markdown_table(rows: list[dict[str, Any] | list[dict[str, Any]]]) -> str:
    """Rows: a published row (a dict) or one world/profile's missions over the seeds."""
    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    lines += ["| " + " | ".join(row_cells(r) if isinstance(r, dict) else aggregate_cells(r))
              + " |" for r in rows]
    return "\n".join(lines)


def parse_seeds(text: str) -> list[int]:
    """'0-9' or '0,3,5' -> the seeds."""
    out: list[int] = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        out += list(range(int(a), int(b) + 1)) if b else [int(a)]
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-9", help="e.g. 0-9 or 0,4,7")
    ap.add_argument("--other-seeds", default=None,
                    help="seeds for the worlds other than box (default: --seeds)")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="markdown file to write")
    ap.add_argument("--max-time", type=float, default=None,
                    help="mission time limit for the non-empty worlds, s (default: the "
                         "profile's mission.max_time_s)")
    ap.add_argument("--keep", type=Path, default=None,
                    help="keep the mission output folders here")
    ap.add_argument("--profiles", default=",".join(PROFILES),
                    help="which profiles to fly (default: thesis,snamd)")
    ap.add_argument("--config", default=None,
                    help="a config YAML laid over the snamd profile (e.g. a candidate change)")
    args = ap.parse_args(argv)
    profiles = tuple(p for p in PROFILES if p in args.profiles.split(","))
    if not profiles:
        ap.error(f"--profiles: none of {', '.join(PROFILES)}")

    worlds = bundled_worlds()
    order = [w for w in worlds if w != EMPTY_WORLD] + \
        ([EMPTY_WORLD] if EMPTY_WORLD in worlds else [])
    wall0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="compare_thesis_") as tmp:
        out_root = str(args.keep) if args.keep else tmp
        seeds = parse_seeds(args.seeds)
        other = parse_seeds(args.other_seeds) if args.other_seeds else seeds
        jobs = [(w, p, seed, EMPTY_TIME_S if w == EMPTY_WORLD else args.max_time,
                 str(Path(out_root) / f"seed{seed}"), args.config) for w in order for p in profiles
                for seed in (seeds if w == "box" else other)]
        # the long missions first
        run_order = sorted(jobs, key=lambda j: (j[0] == EMPTY_WORLD, j[1] != "thesis"))
        results: dict[tuple[str, str], list[dict[str, Any]]] = {}
        with mp.get_context("spawn").Pool(WORKERS) as pool:
            for r in pool.imap_unordered(fly, run_order):
                results.setdefault((r["world"], r["profile"]), []).append(r)
                print(f"  {r['world']:<12} {r['profile']:<7} seed {r['seed']} "
                      f"{r['end_reason']:<14} "
                      f"{r['flight_time_s']:6.1f} s flown in {r['wall_s']:5.1f} s",
                      flush=True)
    wall = time.perf_counter() - wall0

    rows: list[dict[str, Any] | list[dict[str, Any]]] = []
    for w in order:
        if w == "box":
            rows.append(THESIS_BOX)
        rows += [sorted(results[(w, p)], key=lambda r: r["seed"]) for p in profiles]
    table = markdown_table(rows)
    cmd = "benchmarks/compare_thesis.py " + " ".join(shlex.quote(a) for a in
                                                     (argv if argv is not None
                                                      else sys.argv[1:]))
    limit = "the profile's mission.max_time_s" if args.max_time is None \
        else f"{args.max_time:g} s"
    doc = "\n".join([
        "# SNAM: thesis profile vs snamd profile (lock-step simulator)",
        "",
        f"Generated by `{cmd.strip()}`; seeds {args.seeds} on box, "
        f"{args.other_seeds or args.seeds} on the other worlds; code {git_version()}; "
        f"{len(jobs)} missions in {wall:.0f} s wall on {WORKERS} workers.",
        f"Missions end at loop closure, a give-up or the time limit ({limit}); "
        f"`{EMPTY_WORLD}` is flown for {EMPTY_TIME_S:g} s to count false contacts. "
        "Each cell is the range (min..max) over the seeds. The row *thesis, published* "
        "holds the thesis' own figures for its box flight (ch. 4.5; one real flight, "
        "stopped by hand after one loop) for reference.",
        "",
        table,
        "",
    ])
    print()
    print(table)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(doc)
    print(f"\nwritten to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
