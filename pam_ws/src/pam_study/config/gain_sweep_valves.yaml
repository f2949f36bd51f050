# Where the paper's law stops holding the constraint: the gain lambda_s of (41) against the lower valve
# bound v_min (u_l = u_o + u >= v_min limits how hard the law can push: u >= v_min - u_o), 100 seeds,
# x1(0) spread three times Section VI's, the random disturbance amplitude spread +-50 % per seed.
# (With the paper's unlimited valves, gain_sweep_c_lambda.yaml holds the constraint at every c, lambda_s.)
name: gain_sweep_valves
base: {simulation: {x1_0_base: 0.7, x1_0_spread: 0.3}}   # Section VI otherwise
controllers: [barrier]
trials: 10
seeds: 100
grid:
  valves.v_min: [-5.0, -2.5, -1.5, -1.0, -0.5, 0.0]
  controller.lambda_s: [0.2, 1.0, 5.0]
spread:
  disturbance.a_rand: 0.5
chunk: 25
budget: {max_trials: 100000, max_hours: 1.0, trials_per_second: 300}
best: {metric: max_e1, statistic: p95, constraint_fraction: 1.0}
