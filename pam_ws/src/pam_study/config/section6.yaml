# The Section VI experiment (pam_offline defaults), the base of the shipped studies.
trial: {T: 7.0, dt: 0.001, t_delta: 1.0, b_eps: 0.15}
simulation: {substeps: 1, x1_0_base: 0.7, x1_0_spread: 0.1}
controller: {name: barrier}
trials: 30
