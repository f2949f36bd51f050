# ilc_node for the paper: the barrier ILC (29)-(46) with Section VI gains.
ilc_node:
  ros__parameters:
    controller: barrier
    rate_hz: 1000.0
    T: 7.0
    t_delta: 1.0
    b_eps: 0.15
    u_o: 2.5
    delta_u: 1.0
    valve_v_min: -20.0
    valve_v_max: 25.0
    weights_dir: ""           # set it to keep what is learned across restarts
    fresh_start: false
    auto_advance: false
    barrier:
      c: 5.0
      lambda_s: 5.0
      mu: 0.1
      gamma_1: 5.0
      gamma_2: 1.0
      gamma_3: 0.05
      eta_bar: 20.0
      varpi_bar: 10.0
      epsN_bar: 2.0
      rbf_m: 5
      rbf_layout: diagonal
      rbf_low: -2.0
      rbf_high: 2.0
      rbf_width: 3.0
      guard_margin: 0.02
