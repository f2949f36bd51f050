# Where the paper's law stops holding the constraint: the gain lambda_s of (41) against the valve range of
# a rig (v_min = 0 V: no negative voltage; v_max swept from the paper's unlimited 25 V down to 10 V; each
# channel of (1) is clipped on its own, u_l = clip(u_o + u), u_r = clip(u_o - u): past |u| = u_o = 2.5 one
# muscle is at 0 V and only the other, capped at v_max, still pushes), 100 seeds, x1(0) spread three times Section VI's,
# the random disturbance amplitude spread +-50 % per seed.  (Each bound alone, v_min = 0 with v_max = 25
# or v_max = 7.5 with v_min = -20, held the constraint in every trial of 100 seeds.)
# (With the paper's unlimited valves, gain_sweep_c_lambda.yaml holds the constraint at every c, lambda_s.)
name: gain_sweep_valves
base: {simulation: {start_pose_rad: 0.7, x1_0_spread: 0.3}, valves: {valve_v_min: 0.0, valve_v_max: 25.0}}   # Section VI otherwise
controllers: [barrier]
trials: 10
seeds: 100
grid:
  valves.valve_v_max: [25.0, 15.0, 12.5, 10.0]
  controller.lambda_s: [0.2, 1.0, 5.0, 20.0]
spread:
  disturbance.a_rand: 0.5
chunk: 25
budget: {max_trials: 100000, max_hours: 1.0, trials_per_second: 300}
best: {metric: max_e1, statistic: p95, constraint_fraction: 1.0}
