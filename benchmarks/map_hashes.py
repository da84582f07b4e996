"""The map.ply of every bundled world, both profiles, as a sha256: the refactor's witness.

A change that means to keep behaviour (issue 10's redesign) must leave these hashes as they
are; a change that means to alter the navigation shows exactly which missions it altered.
Each mission is flown in lock-step (sim_bridge.mission.run_sim) to its own end, without the
recording or the picture, so only the map is compared.

Usage: .venv/bin/python benchmarks/map_hashes.py [--seeds 0,1] [--out FILE]
       .venv/bin/python benchmarks/map_hashes.py --check FILE   # exit 1 on any difference
"""

from __future__ import annotations

import argparse
import hashlib
import json
import multiprocessing as mp
import sys
import tempfile
from pathlib import Path

from sim_bridge.mission import run_sim
from sim_bridge.worlds import bundled_worlds, load_world
from snamd.config import load_config

PROFILES = ("snamd", "thesis")
EMPTY_TIME_S = 30.0


def _fly(job: tuple[str, str, int]) -> tuple[str, str]:
    world, profile, seed = job
    cfg = load_config(None, None if profile == "snamd" else profile)
    max_time = EMPTY_TIME_S if world == "empty" else None
    with tempfile.TemporaryDirectory() as tmp:
        run_sim(load_world(world), cfg, tmp, seed=seed, max_time_s=max_time,
                record=False, write_png=False)
        digest = hashlib.sha256((Path(tmp) / "map.ply").read_bytes()).hexdigest()
    return f"{world}/{profile}/seed{seed}", digest


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0", help="comma-separated seeds (default 0)")
    ap.add_argument("--out", help="write the hashes as JSON here")
    ap.add_argument("--check", help="compare with a JSON file written by --out")
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args(argv)
    ref = json.loads(Path(args.check).read_text()) if args.check else None
    seeds = sorted({int(k.rsplit("seed", 1)[1]) for k in ref}) if ref else \
        [int(s) for s in args.seeds.split(",")]
    jobs = [(w, p, s) for w in bundled_worlds() for p in PROFILES for s in seeds]
    with mp.get_context("spawn").Pool(args.jobs) as pool:
        got = dict(pool.map(_fly, jobs))
    for key in sorted(got):
        mark = "" if ref is None else ("  same" if ref.get(key) == got[key] else "  CHANGED")
        print(f"{key:32s} {got[key][:16]}{mark}")
    if args.out:
        Path(args.out).write_text(json.dumps(got, indent=1, sort_keys=True) + "\n")
    if ref is not None:
        changed = sorted(k for k in ref if ref[k] != got.get(k))
        print(f"{len(ref) - len(changed)}/{len(ref)} maps byte-identical")
        return 1 if changed else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
