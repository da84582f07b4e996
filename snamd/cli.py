"""Command line: argument parsing, progress and summary tables; no business logic here."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from .config import ConfigError, load_config


def _fail(msg: str, code: int = 2) -> int:
    print(f"snamd: error: {msg}", file=sys.stderr)
    return code


def cmd_sim(args: argparse.Namespace) -> int:
    from .stop_signals import StopSignals

    # SIGTERM/SIGINT (from here on) end the mission through the core's stop: files written
    stop = StopSignals().install()
    try:
        from sim_bridge.sim_config import load_sim_config
        from sim_bridge.worlds import WorldError, load_world
    except ImportError as e:  # pragma: no cover - sim extra missing
        return _fail(f"the simulator needs the 'sim' extra ({e}); pip install 'snamd[sim,viz]'")
    from .sim_runner import run_sim

    try:
        cfg = load_config(args.config, args.profile)
        world = load_world(args.world)
        sim_cfg = load_sim_config(args.sim_config)
    except (ConfigError, WorldError) as e:
        return _fail(str(e))
    if args.max_time is not None and not 1.0 <= args.max_time <= 86400.0:
        return _fail(f"--max-time: {args.max_time:g} is out of range [1, 86400] seconds")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        return _fail(f"--out: {out} exists and is not a folder")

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
        return _fail(f"cannot write the mission outputs: {e}", 1)
    from sim_bridge.metrics import format_summary_table

    wall = time.monotonic() - wall0
    print(format_summary_table(res.metrics))
    print(f"wall time {wall:.1f} s ({res.metrics.get('flight_time_s') or 0:.1f} s flown); "
          f"outputs in {out}/ (map.ply, trajectory.csv, metrics.json, map.png)")
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    import faulthandler
    import logging

    from .daemon import run_daemon
    from .daemon_config import load_daemon_config

    try:
        fc = load_daemon_config(args.config, args.profile)
    except ConfigError as e:
        return _fail(str(e))
    # a watchdog kill (SIGABRT) or a crash leaves the stuck loop's Python stack in the log
    faulthandler.enable()
    logging.basicConfig(level=getattr(logging, args.log_level.upper()),
                        format="%(asctime)s %(levelname)-7s %(name)s: %(message)s",
                        stream=sys.stderr)
    return run_daemon(fc, mission_dir=args.mission_dir)


def cmd_demo(args: argparse.Namespace) -> int:
    from .stop_signals import StopSignals

    # SIGTERM/SIGINT (from here on; PID 1 in a container has no default action) stop the
    # daemon's mission (Hold), then the autopilot; the files and the summary follow
    stop = StopSignals().install()
    try:
        from sim_bridge.metrics import format_summary_table
        from sim_bridge.sim_config import load_sim_config
        from sim_bridge.worlds import WorldError, load_world
    except ImportError as e:  # pragma: no cover - sim extra missing
        return _fail(f"the demo needs the 'sim' extra ({e}); pip install 'snamd[sim,viz]'")
    from .demo import default_out, run_demo

    if not 0.5 <= args.speed <= 5.0:
        return _fail(f"--speed: {args.speed:g} is out of range [0.5, 5] (MAVSDK's timers are "
                     "wall-clock)")
    if args.max_time is not None and not 1.0 <= args.max_time <= 86400.0:
        return _fail(f"--max-time: {args.max_time:g} is out of range [1, 86400] seconds")
    try:
        load_world(args.world)
        load_sim_config(args.sim_config)
        if args.config:
            load_config_for_demo(args.config, args.profile)
    except (ConfigError, WorldError) as e:
        return _fail(str(e))
    out = Path(args.out) if args.out else default_out(args.world)
    if out.exists() and not out.is_dir():
        return _fail(f"--out: {out} exists and is not a folder")
    print(f"snamd demo: world {args.world}, speed {args.speed:g}x -> {out}/", flush=True)
    print("  sim autopilot and daemon talk MAVLink over UDP loopback; progress follows",
          flush=True)
    try:
        metrics = run_demo(args.world, out, speed=args.speed, profile=args.profile,
                           config=args.config, seed=args.seed, max_time_s=args.max_time,
                           quiet=args.quiet, sim_config=args.sim_config, stop=stop)
    except (RuntimeError, OSError, ValueError) as e:
        return _fail(f"demo failed: {e}", 1)
    if metrics is None:
        print(f"snamd demo: {stop.signame}: stopped before the mission started; "
              "no mission files", flush=True)
        return 0
    print(format_summary_table(metrics))
    print(f"outputs in {out}/ (map.ply, map.png, trajectory.csv, metrics.json, "
          f"recording.mcap, log.txt)")
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    from .arm_calibrate import calibrate_arms_over_mavlink

    if not 0.5 <= args.duration <= 60.0:
        return _fail(f"--duration: {args.duration:g} is out of range [0.5, 60] seconds")
    return calibrate_arms_over_mavlink(args)


def cmd_worlds_generate(args: argparse.Namespace) -> int:
    try:
        from sim_bridge.worldgen import GenerationError, generate_world, write_world
    except ImportError as e:  # pragma: no cover - sim extra missing
        return _fail(f"the world generator needs the 'sim' extra ({e})")
    if args.seed < 0:
        return _fail(f"--seed: {args.seed} must be >= 0")
    try:
        cfg = load_config(args.config, None)
        gw = generate_world(args.family, args.seed, cfg.vehicle)
        path = write_world(gw, args.out)
    except (ConfigError, GenerationError) as e:
        return _fail(str(e))
    except OSError as e:
        return _fail(f"cannot write {args.out}: {e.strerror or e}", 1)
    x, y, yaw = gw.data["start"]
    print(f"{path}: {gw.data['name']} ({gw.params.get('kind', gw.family)}), start "
          f"[{x:g}, {y:g}] m, yaw {yaw:g} deg")
    return 0


def load_config_for_demo(path: str, profile: str | None) -> None:
    """Validate a user config before two processes are started on it."""
    from .daemon_config import load_daemon_config

    load_daemon_config(path, profile)


class _Parser(argparse.ArgumentParser):
    """Bad arguments are one line (and exit 2), like every other snamd error."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="snamd", description=(
        "Tactile navigation and mapping for a collision-resilient quadrotor (SNAM)."))
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    s = sub.add_parser("sim", help="lock-step simulated mission (core + MuJoCo physics)")
    s.add_argument("--world", default="box", help="bundled world NAME or a world YAML PATH")
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument("--profile", choices=("snamd", "thesis"), default=None,
                   help="parameter profile (default: the config's, else snamd)")
    s.add_argument("--config", default=None, help="snamd YAML config (overlays the profile)")
    s.add_argument("--sim-config", default=None, help="simulator YAML config")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--max-time", type=float, default=None, help="mission time limit, s")
    s.add_argument("--quiet", action="store_true", help="no progress lines")
    s.set_defaults(func=cmd_sim)

    r = sub.add_parser("run", help="the daemon: PX4 over MAVLink, the arms, the mission")
    r.add_argument("--config", default=None,
                   help="daemon YAML config (e.g. /etc/snamd/snamd.yaml); default: built-ins")
    r.add_argument("--profile", choices=("snamd", "thesis"), default=None)
    r.add_argument("--mission-dir", default=None,
                   help="write the (single) mission here instead of STATE_DIRECTORY/missions")
    r.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"))
    r.set_defaults(func=cmd_run)

    c = sub.add_parser("calibrate-arms", help="on the ground: measure the arms' neutral "
                                              "angles and write them into the config")
    c.add_argument("--config", required=True, help="daemon YAML config (rewritten in place)")
    c.add_argument("--duration", type=float, default=3.0, help="still period, s")
    c.add_argument("--connection", default=None, help="MAVLink URL (default: the config's)")
    c.add_argument("--dry-run", action="store_true", help="print, do not write the config")
    c.set_defaults(func=cmd_calibrate)

    from .replay import add_replay_arguments

    add_replay_arguments(sub.add_parser(
        "replay", help="re-run the core on a flight recording; writes the mission files"))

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
    d.add_argument("--quiet", action="store_true", help="no progress lines")
    d.set_defaults(func=cmd_demo)

    from sim_bridge.worldgen import FAMILIES

    w = sub.add_parser("worlds", help="generated world files (the suite benchmark's)")
    wsub = w.add_subparsers(dest="worlds_command", required=True)
    g = wsub.add_parser("generate", help="write one seeded world of a family")
    g.add_argument("--family", required=True, choices=FAMILIES)
    g.add_argument("--seed", type=int, required=True, help="same family + seed, same file")
    g.add_argument("--out", required=True, help="world YAML file to write")
    g.add_argument("--config", default=None,
                   help="snamd YAML config whose vehicle geometry (guards) to plan for")
    g.set_defaults(func=cmd_worlds_generate)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
