# The trial lifecycle's status (pam/trial/status, latched: a late joiner gets the last one), published
# by the reference node at every change of phase (pam_core.trial_lifecycle.status_record: one builder).

# phase: where trial k stands (pam_core.trial_lifecycle.PHASES, in this order)
uint8 IDLE = 0       # no trial running: the plant holds its start pose or the valves at preload
uint8 RUNNING = 1    # trial k runs: its sample 0 is due at start_ns
uint8 ENDED = 2      # trial k ran to its end (sample N answered)
uint8 ABORTED = 3    # trial k was ended before its end; reason says why
uint8 phase

int64 k              # trial index (the learning's iteration, 0 = first)
string reason        # why the phase changed ("" when it needs no reason: started, ended)
int64 start_ns       # ns of the node clock at which sample 0 is due (0 while not known)
float64 duration     # s: T, the trial's length (sample N is due at start_ns + T)
float64 dt           # s: the control period (N = T / dt)
string reference     # the name of the reference trajectory of trial k ("" while not known)
float64 x1_0         # rad: the joint angle at the trial's start; NaN when not known
string trial_id      # the id the plant issued at this trial's reset: 16 lowercase hex characters, "" before the plant answered

# the plant's facts from its reset answer (pam_core.trial_lifecycle.STATUS_FACTS); NaN where the plant did not state one
float64 u_o          # V: the preload voltage of both valves (the valves' rest command)
float64 valve_v_min  # V: the lowest voltage the valves take
float64 valve_v_max  # V: the highest voltage the valves take
