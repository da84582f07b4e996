"""The simulation's ``snamd`` commands: ``snamd sim``, ``snamd demo``, ``snamd worlds``.

snamd's command line knows nothing of the simulator: it finds these through the
``snamd.commands`` entry-point group (``pyproject.toml``), each entry a function that adds
its sub-command to snamd's sub-parsers. Each command is a thin ``main`` over one call
(:func:`sim_bridge.mission.run_sim`, :func:`sim_bridge.demo.run_demo`,
:func:`sim_bridge.worldgen.generate_world`); the heavy imports (MuJoCo, pymavlink) happen
when a command runs, so ``snamd --help`` and ``snamd run`` never pay for them.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from snamd.cli import fail
from snamd.config import ConfigError, load_config


def cmd_sim(args: argparse.Namespace) -> int:
    from snamd.stop_signals import StopSignals

    # SIGTERM/SIGINT (from here on) end the mission through the core's stop: files written
    stop = StopSignals().install()
    try:
        from .metrics import format_summary_table
        from .mission import run_sim
        from .sim_config import load_sim_config
        from .worlds import WorldError, load_world
    except ImportError as e:  # pragma: no cover - sim extra missing
        return fail(f"the simulator needs the 'sim' extra ({e}); pip install 'snamd[sim,viz]'")

    try:
        cfg = load_config(args.config, args.profile)
        world = load_world(args.world)
        sim_cfg = load_sim_config(args.sim_config)
        if args.mission == "explore" or cfg.mission.kind == "explore":
            from .explore_setup import with_explore
            cfg = with_explore(cfg, world)
    except (ConfigError, WorldError) as e:
        return fail(str(e))
    if args.max_time is not None and not 1.0 <= args.max_time <= 86400.0:
        return fail(f"--max-time: {args.max_time:g} is out of range [1, 86400] seconds")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        return fail(f"--out: {out} exists and is not a folder")

    wall0 = time.monotonic()

    def progress(t: float, state, points: int) -> None:
        if not args.quiet:
            rtf = t / max(time.monotonic() - wall0, 1e-6)
            print(f"  t={t:6.1f} s  {state.name:<18} map points {points:6d}  "
                  f"({rtf:4.0f}x real time)",
                  flush=True)

    if not args.quiet:
        print(f"snamd sim: world {world.name}, profile {cfg.profile}, seed {args.seed} -> {out}",
              flush=True)
    try:
        res = run_sim(world, cfg, out, sim_cfg=sim_cfg, seed=args.seed,
                      max_time_s=args.max_time, progress=progress,
                      should_stop=stop.event.is_set)
    except OSError as e:
        return fail(f"cannot write the mission outputs: {e}", 1)

    wall = time.monotonic() - wall0
    print(format_summary_table(res.metrics))
    print(f"wall time {wall:.1f} s ({res.metrics.get('flight_time_s') or 0:.1f} s flown); "
          f"outputs in {out}/ (map.ply, trajectory.csv, metrics.json, map.png, "
          "obstacles.json, map.pgm + map.yaml)")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from snamd.stop_signals import StopSignals

    # SIGTERM/SIGINT (from here on; PID 1 in a container has no default action) stop the
    # daemon's mission (Hold), then the autopilot; the files and the summary follow
    stop = StopSignals().install()
    try:
        from .demo import default_out, run_demo
        from .metrics import format_summary_table
        from .sim_config import load_sim_config
        from .worlds import WorldError, load_world
    except ImportError as e:  # pragma: no cover - sim extra missing
        return fail(f"the demo needs the 'sim' extra ({e}); pip install 'snamd[sim,viz]'")

    if not 0.5 <= args.speed <= 5.0:
        return fail(f"--speed: {args.speed:g} is out of range [0.5, 5] (MAVSDK's timers are "
                    "wall-clock)")
    if not 0 <= args.live_port <= 65535:
        return fail(f"--live-port: {args.live_port} is out of range [0, 65535]")
    if args.max_time is not None and not 1.0 <= args.max_time <= 86400.0:
        return fail(f"--max-time: {args.max_time:g} is out of range [1, 86400] seconds")
    try:
        load_world(args.world)
        load_sim_config(args.sim_config)
        if args.config:
            load_config_for_demo(args.config, args.profile)
    except (ConfigError, WorldError) as e:
        return fail(str(e))
    out = Path(args.out) if args.out else default_out(args.world)
    if out.exists() and not out.is_dir():
        return fail(f"--out: {out} exists and is not a folder")
    if args.autopilot == "px4":
        if args.mission == "explore":
            return fail("--mission explore flies with the sim autopilot only so far "
                        "(PX4 over HIL flies the circumnavigation)")
        from .px4.flight import cmd_demo_px4
        return cmd_demo_px4(args, out, stop)
    print(f"snamd demo: world {args.world}, speed {args.speed:g}x -> {out}/", flush=True)
    print("  sim autopilot and daemon talk MAVLink over UDP loopback; progress follows",
          flush=True)
    try:
        metrics = run_demo(args.world, out, speed=args.speed, profile=args.profile,
                           config=args.config, seed=args.seed, max_time_s=args.max_time,
                           quiet=args.quiet, sim_config=args.sim_config, stop=stop,
                           mission=args.mission, live_port=args.live_port if args.live else None)
    except (RuntimeError, OSError, ValueError) as e:
        return fail(f"demo failed: {e}", 1)
    if metrics is None:
        print(f"snamd demo: {stop.signame}: stopped before the mission started; "
              "no mission files", flush=True)
        return 0
    print(format_summary_table(metrics))
    print(f"outputs in {out}/ (map.ply, map.png, trajectory.csv, metrics.json, "
          f"recording.mcap, log.txt, obstacles.json, map.pgm + map.yaml)")
    return 0


def cmd_worlds_generate(args: argparse.Namespace) -> int:
    from .worldgen import GenerationError, generate_world, write_world

    if args.seed < 0:
        return fail(f"--seed: {args.seed} must be >= 0")
    try:
        cfg = load_config(args.config, None)
        gw = generate_world(args.family, args.seed, cfg.vehicle)
        path = write_world(gw, args.out)
    except (ConfigError, GenerationError) as e:
        return fail(str(e))
    except OSError as e:
        return fail(f"cannot write {args.out}: {e.strerror or e}", 1)
    x, y, yaw = gw.data["start"]
    print(f"{path}: {gw.data['name']} ({gw.params.get('kind', gw.family)}), start "
          f"[{x:g}, {y:g}] m, yaw {yaw:g} deg")
    return 0


def load_config_for_demo(path: str, profile: str | None) -> None:
    """Validate a user config before two processes are started on it."""
    from snamd.daemon_config import load_daemon_config

    load_daemon_config(path, profile)


# ------------------------------------------------------------------ the entry points


def add_sim_command(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser("sim", help="lock-step simulated mission (core + MuJoCo physics)")
    s.add_argument("--world", default="box", help="bundled world NAME or a world YAML PATH")
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument("--profile", choices=("snamd", "thesis"), default=None,
                   help="parameter profile (default: the config's, else snamd)")
    s.add_argument("--config", default=None, help="snamd YAML config (overlays the profile)")
    s.add_argument("--sim-config", default=None, help="simulator YAML config")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--max-time", type=float, default=None, help="mission time limit, s")
    s.add_argument("--mission", choices=("circumnavigate", "explore"), default=None,
                   help="circumnavigate the first obstacle touched (default), or explore the "
                   "whole space (bounds: the config's mission.explore, else the world's extent)")
    s.add_argument("--quiet", action="store_true", help="no progress lines")
    s.set_defaults(func=cmd_sim)


def add_demo_command(sub: argparse._SubParsersAction) -> None:
    d = sub.add_parser("demo", help="a whole simulated mission over MAVLink: sim autopilot "
                                    "+ daemon as separate processes")
    d.add_argument("--world", default="box", help="bundled world NAME or a world YAML PATH")
    d.add_argument("--out", default=None, help="output folder (default out/demo-WORLD-TIME)")
    d.add_argument("--speed", type=float, default=1.0,
                   help="simulated seconds per wall second, 0.5-5 (default 1)")
    d.add_argument("--profile", choices=("snamd", "thesis"), default=None)
    d.add_argument("--config", default=None, help="daemon YAML config to start from")
    d.add_argument("--sim-config", default=None, help="simulator YAML config")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--max-time", type=float, default=None, help="mission time limit, s")
    d.add_argument("--mission", choices=("circumnavigate", "explore"), default=None,
                   help="circumnavigate the first obstacle touched (default), or explore the "
                   "whole space (bounds: the config's mission.explore, else the world's extent)")
    d.add_argument("--quiet", action="store_true", help="no progress lines")
    d.add_argument("--live", action="store_true",
                   help="the daemon serves a live Foxglove view; open the ws:// URL it prints")
    d.add_argument("--live-port", type=int, default=8765, help="its port (0: any free one)")
    d.add_argument("--autopilot", choices=("sim", "px4"), default="sim",
                   help="sim: the PX4-like sim autopilot; px4: real PX4 SITL flying our "
                        "physics over HIL (docs/px4-sitl.md)")
    d.add_argument("--px4", default=None, metavar="BUILD_DIR",
                   help="PX4 px4_sitl_default build (default $SNAMD_PX4, else "
                        "~/.cache/snamd/px4/build/px4_sitl_default)")
    d.add_argument("--px4-position", choices=("vision", "gps"), default="vision",
                   help="with --autopilot px4, what EKF2 fuses: vision = motion capture as "
                        "external vision at 100 Hz (the thesis' lab), gps = HIL_GPS")
    d.set_defaults(func=cmd_demo)


def add_worlds_command(sub: argparse._SubParsersAction) -> None:
    from .worldgen import FAMILIES, ROOM_FAMILIES

    w = sub.add_parser("worlds", help="generated world files (the suite benchmark's)")
    wsub = w.add_subparsers(dest="worlds_command", required=True)
    g = wsub.add_parser("generate", help="write one seeded world of a family")
    g.add_argument("--family", required=True, choices=FAMILIES + ROOM_FAMILIES)
    g.add_argument("--seed", type=int, required=True, help="same family + seed, same file")
    g.add_argument("--out", required=True, help="world YAML file to write")
    g.add_argument("--config", default=None,
                   help="snamd YAML config whose vehicle geometry (guards) to plan for")
    g.set_defaults(func=cmd_worlds_generate)
