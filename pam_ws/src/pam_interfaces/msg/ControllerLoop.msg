# The controller's side of one trial's loop (pam_core.ilc.controller_loop.ControllerLoopFigures):
# what the ILC node saw of the joint states it answered. Nested in TrialSummary.
# Times are of the ILC node's clock; NaN where the trial had too few states for a figure.

int64 states                  # joint states the controller answered in the trial (summary.json: ilc_states)
int64 longest_gap             # samples: the longest run of consecutive samples with no state (ilc_longest_gap)
float64 period_jitter_p99_ms  # ms: p99 of |state interval - its nominal multiple of dt| (ilc_state_period_jitter_p99_ms)
float64 period_max_ms         # ms: the longest interval between two states (ilc_state_period_max_ms)
float64 compute_p50_ms        # ms: median time from a state's arrival to its command's send (ilc_compute_p50_ms)
float64 compute_p99_ms        # ms: p99 of that time (ilc_compute_p99_ms)
float64 compute_max_ms        # ms: the longest of that time (ilc_compute_max_ms)
