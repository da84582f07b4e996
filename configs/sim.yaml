# snamd against the simulated autopilot (sim_bridge) on this machine: `snamd demo` or
# `snamd run --config configs/sim.yaml` next to a running sim autopilot.
profile: snamd

daemon:
  # sim: arms, takes off to takeoff_alt_m and enters OFFBOARD by itself. Never on a real drone.
  mode: sim
  # MAVLink from the sim autopilot, on loopback only (14540: PX4's usual offboard port).
  connection: udpin://127.0.0.1:14540
  end_action: hold              # hold | land
  takeoff_alt_m: 0.7
  arm_ready_timeout_s: 30.0     # sim: wait for PX4's arming checks this long, then arm anyway
  state_dir: ""                 # "" -> $STATE_DIRECTORY, else ./missions
  geofence_min_enu_m: [-5.0, -5.0, 0.2]
  geofence_max_enu_m: [5.0, 5.0, 2.0]
  max_setpoint_step_m: 0.5
  max_tilt_deg: 30
  odom_timeout_s: 0.2
  loop_stall_s: 0.2

arms:
  # The simulator's arm-angle feed over UDP (sim_bridge/arm_feed.py) instead of BNO055s.
  source: udp
  udp_host: 127.0.0.1
  udp_port: 14561

vehicle:
  arm_neutral_deg: [0.0, 0.0, 0.0, 0.0]

live:
  # The live Foxglove view (`snamd demo --live` turns it on): ws://127.0.0.1:8765.
  enabled: false
  port: 8765
  bind_address: 127.0.0.1
