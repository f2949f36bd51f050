# The Section VI experiment (pam_offline defaults), the base of the shipped studies.
trial: {rate_hz: 1000.0, T: 7.0, t_delta: 1.0, b_eps: 0.15}
simulation: {substeps: 1, start_pose_rad: 0.7, x1_0_spread: 0.1}
controller: {name: barrier}
trials: 30
