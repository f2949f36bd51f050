# The study the paper did not do: 1000 seeds, x1(0) spread three times Section VI's (x1(0) in [0.7, 1.0]) and the disturbance
# amplitudes drawn per seed around Section VI's (+-50 %), barrier, barrier_rim and PID on the same seeds.
name: robustness_section6
base: section6.yaml
controllers: [barrier, barrier_rim, pid]
trials: 30
seeds: 1000
grid:
  simulation.x1_0_spread: [0.3]
spread:
  disturbance.a_sin: 0.5
  disturbance.a_sgn: 0.5
  disturbance.a_rand: 0.5
spread_seed: 2026
chunk: 50
budget: {max_trials: 400000, max_hours: 2.0, max_memory_mb: 8000, trials_per_second: 300}
best: {metric: max_e1, statistic: p95, constraint_fraction: 1.0}
