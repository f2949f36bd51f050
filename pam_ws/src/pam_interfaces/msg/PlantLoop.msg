# The plant's side of one realtime trial's loop (pam/plant/loop, one per trial, the last 100 kept for
# late joiners; pam_core.loop_stats.TrialLoop.figures): when each period ticked and when the command
# answering its state arrived, over samples 0 .. the last answered one. Times are of the plant's clock.

int64 k                       # the trial
int64 samples                 # samples the figures span (0 .. the last answered one, at most N + 1)
float64 on_time               # share (0..1) of those samples whose command arrived before the next tick
float64 latency_p50_ms        # ms: median tick -> command arrival
float64 latency_p99_ms        # ms: p99 of tick -> command arrival
float64 latency_max_ms        # ms: the longest tick -> command arrival
int64 overruns                # grid periods skipped by late ticks since the trial's reset
int64 missed                  # samples whose command came late or never (the valves ran on the previous command)
int64 missed_run_max          # the longest run of consecutive missed samples (0: none missed)
int64 missed_run_start        # the first sample of that run; -1 when none was missed
float64 period_jitter_p99_ms  # ms: p99 of |tick interval - dt|
float64 tick_lateness_p99_ms  # ms: p99 of |tick time - its grid time| (the timer's lateness)
float64 device_io_p50_ms      # ms: median of the device's own time per period (read of the state + write of the command)
float64 device_io_p99_ms      # ms: p99 of that time
float64 device_io_max_ms      # ms: the longest of that time
string warning                # the missed-deadline burst warning of the plant node (pam_core.loop_stats.miss_burst); "" when none
