"""Suite benchmark: generated worlds (sim_bridge.worldgen) flown in lock-step, one table.

Every family x world seed x sim seed is one ``sim_bridge.mission.run_sim`` mission (as
``snamd sim`` flies it; no recording, no map.png), in a pool of ``--jobs`` processes.
World seeds are ``--world-seed0`` .. ``+ --worlds - 1``; sim seeds (sensor noise) are
``0 .. --seeds - 1``. A flight reproduces with ``snamd worlds generate --family F --seed W
--out w.yaml && snamd sim --world w.yaml --seed S --max-time T``.

Time limit: ``--max-time S``, or by default a budget per world of ``BUDGET_BASE_S`` plus
``BUDGET_LAPS`` times the outline's length at the profile's traverse speed (the box's
4.4 m close in 65 s against a budget of 134 s), so a large room is not cut short and a
stuck flight does not fly 600 s.

A flight *succeeds* when the loop closes with coverage of the reachable outline >= 95 %,
precision (map points within 5 cm of a true surface) >= 98 % and mean error <= 5 mm. The
reachable outline is what a propeller guard can touch at all (sim_bridge.reachability: a
guard disc fits there, on the side the vehicle flies): the deepest r / tan(theta / 2) of a
concave corner of angle theta is out of any guard's reach, so counting it would measure the
corner, not the navigation. Convex outlines are reachable everywhere; the table shows the
plain coverage, the reachable share and the coverage of it side by side. It *ends away* from
the obstacle when its final position is farther than ``AWAY_M`` from every true surface:
a give-up returns to the safe point, the last contact stood off ``recover_backoff_m``
(0.25 m) along its normal, and the vehicle's centre sits 0.20-0.27 m (its reach) off the
wall it touches, so a safe point lies up to 0.52 m from the outline, a little more at a
vertex, where the contact's normal is not the nearest surface's. 0.6 m tells that from a
flight into free space (it was 0.5 m until a safe point at 0.525 m counted as "away").

The table (printed, and with ``--out`` written as markdown with the command line, date,
code version, library versions and machine) has one row per family and an overall row:
success rate, loop closures, mean coverage, precision and mean error, the time to close
the loop, the end reasons and the flights that ended away; then one row per flight.
``--log FILE.jsonl`` appends each flight's row as it lands; ``--table-from FILE.jsonl``
prints (and writes) the table of such a log without flying (a partial run's figures).

Usage: .venv/bin/python benchmarks/world_suite.py [--families rectangle,round]
       [--worlds 10] [--seeds 2] [--world-seed0 0] [--profile snamd] [--max-time S]
       [--jobs N] [--out benchmarks/results/world_suite.md] [--log FILE.jsonl]
       [--keep DIR] [--table-from FILE.jsonl] [--note TEXT]
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import multiprocessing as mp
import os
import platform
import shlex
import subprocess
import sys
import tempfile
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:   # run as a script from anywhere
    sys.path.insert(0, str(ROOT))

from sim_bridge.worldgen import FAMILIES  # noqa: E402

DEFAULT_OUT = ROOT / "benchmarks" / "results" / "world_suite.md"
SUCCESS_COVERAGE = 0.95
SUCCESS_PRECISION = 0.98
SUCCESS_MEAN_ERROR_M = 0.005
AWAY_M = 0.6
BUDGET_BASE_S = 60.0
BUDGET_LAPS = 2.0


@dataclass(frozen=True)
class FlightJob:
    family: str
    world_seed: int
    sim_seed: int
    profile: str = "snamd"
    max_time_s: float | None = None     # None: the per-world budget
    out_root: str = ""                  # "" : a temporary folder, removed afterwards
    config: str | None = None           # a YAML overlay on the profile (snamd's format)


def time_budget_s(outline_m: float, traverse_speed_m_s: float) -> float:
    """Default mission time limit: start-up plus ``BUDGET_LAPS`` laps of the outline."""
    return BUDGET_BASE_S + BUDGET_LAPS * outline_m / traverse_speed_m_s


def succeeded(row: dict[str, Any]) -> bool:
    """The suite's criterion (module docstring); None figures fail."""
    cov, prec, err = row.get("reach_coverage"), row.get("precision"), row.get("mean_error_m")
    return bool(row.get("loop_closed")) and cov is not None and prec is not None \
        and err is not None and cov >= SUCCESS_COVERAGE and prec >= SUCCESS_PRECISION \
        and err <= SUCCESS_MEAN_ERROR_M


def fly(job: FlightJob) -> dict[str, Any]:
    """One mission in a worker: generate the world, fly it, return the flight's row."""
    import numpy as np

    from sim_bridge.mission import run_sim
    from sim_bridge.reachability import reachable_coverage
    from sim_bridge.worldgen import generate_world, outline_length_m, write_world
    from snamd.config import load_config

    t0 = time.perf_counter()
    cfg = load_config(job.config, job.profile)
    gw = generate_world(job.family, job.world_seed, cfg.vehicle)
    world = gw.world()
    budget = job.max_time_s if job.max_time_s is not None else \
        time_budget_s(outline_length_m(world), cfg.control.traverse_speed_m_s)
    with tempfile.TemporaryDirectory(prefix="world_suite_") as tmp:
        out = Path(job.out_root or tmp) / f"{gw.data['name']}_s{job.sim_seed}"
        write_world(gw, out / "world.yaml")
        res = run_sim(world, cfg, out, seed=job.sim_seed, max_time_s=budget,
                      write_png=False, record=False)
    m, mm = res.metrics, res.metrics["map"]
    final = np.asarray(res.log.xy[-1] if res.log.xy else world.start_xy_m, float)
    final_d = float(world.surface_distance_m(final[None, :])[0])
    reach_cov, reachable = reachable_coverage(world, res.map_points, cfg.vehicle.guard_radius_m,
                                              tol_m=mm["tol_m"])
    row = {
        **asdict(job), "world": gw.data["name"], "kind": gw.params.get("kind", job.family),
        "max_time_s": budget, "end_reason": m["end_reason"], "loop_closed": m["loop_closed"],
        "flight_time_s": m["flight_time_s"], "coverage": mm["coverage"],
        "reach_coverage": reach_cov, "reachable": reachable,
        "precision": mm["precision"], "mean_error_m": mm["mean_error_m"],
        "points": mm["points"], "recoveries": m.get("recoveries", 0),
        "final_distance_m": final_d, "ended_away": final_d > AWAY_M,
        "wall_s": time.perf_counter() - t0,
    }
    row["success"] = succeeded(row)
    return row


# ------------------------------------------------------------------ table


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f} %"


def _mean(xs: list[float]) -> float | None:
    return sum(xs) / len(xs) if xs else None


def _vals(rows: list[dict[str, Any]], key: str) -> list[float]:
    return [r[key] for r in rows if r.get(key) is not None]


SUMMARY_COLUMNS = ("family", "flights", "success", "loop closed", "coverage (mean)",
                   "reachable outline (mean)", "coverage of it (mean)",
                   "precision (mean)", "mean error [mm] (mean)",
                   "time to close the loop [s] mean (min-max)", "end reasons",
                   f"ended away (> {AWAY_M:g} m)")


def summary_cells(label: str, rows: list[dict[str, Any]]) -> list[str]:
    n = len(rows)
    ok = sum(1 for r in rows if r["success"])
    closed = [r["flight_time_s"] for r in rows if r["loop_closed"]]
    err = _mean(_vals(rows, "mean_error_m"))
    reasons = Counter(str(r["end_reason"]) for r in rows)
    away = sum(1 for r in rows if r["ended_away"])
    return [
        label, str(n), f"{ok}/{n} ({100 * ok / n:.0f} %)" if n else "-",
        f"{len(closed)}/{n}", _pct(_mean(_vals(rows, "coverage"))),
        _pct(_mean(_vals(rows, "reachable"))), _pct(_mean(_vals(rows, "reach_coverage"))),
        _pct(_mean(_vals(rows, "precision"))), "-" if err is None else f"{1000 * err:.1f}",
        f"{_mean(closed):.1f} ({min(closed):.1f}-{max(closed):.1f})" if closed else "-",
        ", ".join(f"{k} {v}" for k, v in sorted(reasons.items(), key=lambda kv: -kv[1])),
        f"**{away}**" if away else "0",
    ]


FLIGHT_COLUMNS = ("world", "kind", "sim seed", "end reason", "flight time [s]", "limit [s]",
                  "coverage", "reachable", "coverage of it", "precision", "mean error [mm]",
                  "final distance [m]", "success")


def flight_cells(r: dict[str, Any]) -> list[str]:
    err = r["mean_error_m"]
    d = f"{r['final_distance_m']:.2f}"
    return [r["world"], str(r["kind"]), str(r["sim_seed"]), str(r["end_reason"]),
            f"{r['flight_time_s']:.1f}", f"{r['max_time_s']:.0f}", _pct(r["coverage"]),
            _pct(r.get("reachable")), _pct(r.get("reach_coverage")),
            _pct(r["precision"]), "-" if err is None else f"{1000 * err:.1f}",
            f"**{d} away**" if r["ended_away"] else d, "yes" if r["success"] else "no"]


def _md(columns: tuple[str, ...], body: list[list[str]]) -> str:
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    return "\n".join(lines + ["| " + " | ".join(c) + " |" for c in body])


def _order(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    fam = {f: i for i, f in enumerate(FAMILIES)}
    return sorted(rows, key=lambda r: (fam.get(r["family"], 99), r["world_seed"],
                                       r["sim_seed"]))


def summary_table(rows: list[dict[str, Any]]) -> str:
    rows = _order(rows)
    fams = [f for f in FAMILIES if any(r["family"] == f for r in rows)]
    body = [summary_cells(f, [r for r in rows if r["family"] == f]) for f in fams]
    body.append(summary_cells("**all**", rows))
    return _md(SUMMARY_COLUMNS, body)


def flights_table(rows: list[dict[str, Any]]) -> str:
    return _md(FLIGHT_COLUMNS, [flight_cells(r) for r in _order(rows)])


# ------------------------------------------------------------------ the run (shell)


def git_version() -> str:
    """The checkout's commit (``git describe --dirty``) a results file names."""
    try:
        r = subprocess.run(["git", "describe", "--always", "--dirty"], cwd=ROOT,
                           capture_output=True, text=True, timeout=10)
        return r.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _versions() -> str:
    from importlib import metadata

    out = [f"Python {platform.python_version()}"]
    for pkg in ("mujoco", "numpy", "filterpy"):
        try:
            out.append(f"{pkg} {metadata.version(pkg)}")
        except metadata.PackageNotFoundError:
            out.append(f"{pkg} -")
    return ", ".join(out)


def _machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{platform.system()} {platform.release()}, {cpu}, {os.cpu_count()} cores"


def document(rows: list[dict[str, Any]], command: str, note: str) -> str:
    return "\n".join([
        "# World suite: generated worlds flown in lock-step",
        "",
        f"Generated by `{command}` on {dt.datetime.now(dt.UTC):%Y-%m-%d %H:%M} UTC; "
        f"code {git_version()}; {_versions()}; {_machine()}.",
        note,
        "",
        f"Success: loop closed, coverage of the reachable outline (what a guard can touch "
        f"at all, sim_bridge/reachability.py) >= {100 * SUCCESS_COVERAGE:g} %, precision "
        f"(<= 5 cm) >= {100 * SUCCESS_PRECISION:g} %, mean error <= "
        f"{1000 * SUCCESS_MEAN_ERROR_M:g} mm. Ended away: final position more than "
        f"{AWAY_M:g} m from every true surface. Coverage, precision and error are means over "
        "the flights that have them; the time to close the loop is over the flights that "
        "closed it.",
        "",
        summary_table(rows),
        "",
        "## Every flight",
        "",
        flights_table(rows),
        "",
    ])


def _read_log(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--families", default=",".join(FAMILIES),
                    help=f"comma-separated, of {', '.join(FAMILIES)} (default all)")
    ap.add_argument("--worlds", type=int, default=10, help="world seeds per family")
    ap.add_argument("--world-seed0", type=int, default=0, help="first world seed")
    ap.add_argument("--seeds", type=int, default=2, help="sim seeds per world")
    ap.add_argument("--profile", choices=("snamd", "thesis"), default="snamd")
    ap.add_argument("--config", help="a config YAML laid over the profile (every flight)")
    ap.add_argument("--max-time", type=float, default=None,
                    help="mission time limit, s (default: the per-world budget)")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1,
                    help="worker processes (default: every core)")
    ap.add_argument("--out", type=Path, default=None, help="markdown file to write")
    ap.add_argument("--log", type=Path, default=None, help="append each flight (JSON lines)")
    ap.add_argument("--keep", type=Path, default=None, help="keep the mission folders here")
    ap.add_argument("--table-from", type=Path, default=None,
                    help="no flights: the table of a --log file")
    ap.add_argument("--note", default="", help="a sentence added under the header")
    args = ap.parse_args(argv)
    command = "benchmarks/world_suite.py " + " ".join(
        shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:]))
    command = command.strip()

    if args.table_from is not None:
        rows = _read_log(args.table_from)
        fams = sorted({r["family"] for r in rows})
        note = (f"Table of the flight log `{args.table_from}`: {len(rows)} flights "
                f"({', '.join(fams)}; world seeds {min(r['world_seed'] for r in rows)}-"
                f"{max(r['world_seed'] for r in rows)}), as far as that run had flown.")
    else:
        fams = [f.strip() for f in args.families.split(",") if f.strip()]
        bad = [f for f in fams if f not in FAMILIES]
        if bad or not fams:
            ap.error(f"--families: {', '.join(bad) or 'none given'} (of {', '.join(FAMILIES)})")
        if args.worlds < 1 or args.seeds < 1 or args.jobs < 1 or args.world_seed0 < 0:
            ap.error("--worlds, --seeds and --jobs must be >= 1, --world-seed0 >= 0")
        if args.max_time is not None and not 1.0 <= args.max_time <= 86400.0:
            ap.error(f"--max-time: {args.max_time:g} is out of range [1, 86400] s")
        out_root = str(args.keep) if args.keep else ""
        # interleaved, so a partial run covers every family
        jobs = [FlightJob(f, w, s, args.profile, args.max_time, out_root, args.config)
                for w in range(args.world_seed0, args.world_seed0 + args.worlds)
                for s in range(args.seeds) for f in fams]
        print(f"world suite: {len(jobs)} flights ({len(fams)} families x {args.worlds} "
              f"worlds x {args.seeds} seeds), profile {args.profile}, {args.jobs} jobs",
              flush=True)
        wall0 = time.perf_counter()
        rows = []
        with ProcessPoolExecutor(max_workers=args.jobs,
                                 mp_context=mp.get_context("spawn")) as pool:
            futures = [pool.submit(fly, j) for j in jobs]
            for k, fut in enumerate(as_completed(futures), 1):
                r = fut.result()
                rows.append(r)
                if args.log:
                    with args.log.open("a") as f:
                        f.write(json.dumps(r) + "\n")
                print(f"  [{k:3d}/{len(jobs)}] {r['world']:<15} s{r['sim_seed']} "
                      f"{r['end_reason']:<14} {r['flight_time_s']:6.1f} s flown in "
                      f"{r['wall_s']:5.1f} s  cov {_pct(r['coverage'])}  "
                      f"{'ok' if r['success'] else 'FAIL'}"
                      f"{'  ENDED AWAY' if r['ended_away'] else ''}", flush=True)
        wall = time.perf_counter() - wall0
        limit = "the per-world budget (60 s + 2 laps of the outline at the traverse speed)" \
            if args.max_time is None else f"{args.max_time:g} s"
        note = (f"{len(rows)} flights ({len(fams)} families x {args.worlds} worlds from seed "
                f"{args.world_seed0} x {args.seeds} sim seeds), profile {args.profile}"
                f"{', config ' + args.config if args.config else ''}, time "
                f"limit {limit}; {wall:.0f} s wall on {args.jobs} worker processes.")
    if args.note:
        note += " " + args.note
    print()
    print(summary_table(rows))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(document(rows, command, note))
        print(f"\nwritten to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
