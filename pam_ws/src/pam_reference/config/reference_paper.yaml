# reference_node for the paper: (74)-(75) alternating, T = 7 s at 1 kHz.
reference_node:
  ros__parameters:
    rate_hz: 1000.0
    T: 7.0
    trajectories: paper       # or the path of a trajectory-set YAML (see pam_core.reference.trajectories)
    first_trial: 0
