# Sensitivity of the late error to c and lambda_s around the paper's defaults (5, 5), with its unlimited valves; the
# guard at its default, 100 seeds, the random disturbance amplitude spread +-50 % per seed.
name: gain_sweep_barrier
base: section6.yaml
controllers: [barrier]
trials: 10
seeds: 100
grid:
  controller.c: [0.2, 0.5, 1.0, 2.0, 5.0]
  controller.lambda_s: [0.05, 0.2, 1.0, 5.0]
spread:
  disturbance.a_rand: 0.5
chunk: 25
budget: {max_trials: 100000, max_hours: 1.0, trials_per_second: 300}
best: {metric: max_e1, statistic: p95, constraint_fraction: 1.0}
