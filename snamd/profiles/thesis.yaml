# The thesis profile: SNAM as the 2023 thesis flew it (chapter 3, Table 1, chapter 4).
# An overlay on the schema defaults of snamd/config.py; everything the thesis does
# differently from snamd is stated here (tests/test_config.py holds that).
filters:
  wrench_filter: moving_average      # eq 3.4, 50 samples at 50 Hz
wrench:
  source: odometry                   # the lab's residual estimator
thresholds:
  f_map_n: 1.51                      # Table 1 delta_map
  turn_max_deg: 180.0                # Algorithm 2's text: about 180 deg
control:
  advance: frontier                  # eq 3.11: setpoint d_step ahead
  turning_mode: hold                 # Algorithm 2: x_sp held (about the release point)
  contact_adm_m: 1.0                 # eq 3.9, the lab's m = 1, d = k = 24.5
  contact_adm_d: 24.5
  contact_adm_k: 24.5
  force_feedforward: false
mission:
  recover_enabled: false             # the thesis has no recovery
  # "Upon reaching back to the initial point of contact the navigation algorithm is
  # terminated" (ch. 4.5; the thesis stopped it by hand): the same loop-closure test as
  # snamd, back within loop_tolerance_m of the first contact after loop_min_travel_m
  loop_closure_enabled: true
  loop_start_path_m: 0.0             # the first contact point alone
  loop_overlap_m: 0.0                # and ended there (snamd goes on 0.5 m, mapping the
  #                                    first face, touched before the mapping settled)
  loop_min_turn_deg: 0.0             # "reaching back" is all the thesis asks (snamd also
  #                                    wants the path turned 200 deg: snamd/winding.py)
mapping:
  mapper: block                      # Algorithm 4
