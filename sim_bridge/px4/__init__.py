"""Real PX4 SITL for snamd: the build script (build_px4.sh), the launcher, a flight
against PX4 SIH, and (hil.py) our physics as PX4's simulator. See docs/px4-sitl.md."""
