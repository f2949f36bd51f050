# One trial's summary: the ILC node's on pam/trial/summary (one per trial, the last 100 kept for late
# joiners), and summary.json's trial entry (pam_contract.records builds both from one definition).
# Figures of the paper's trial (pam_core.ilc.metrics): e1 = x1d - x1 (rad), e2 = x2d - x2 (rad/s),
# eps1 the filtered error of the constraint (rad), over [0, T] or the late window [t_delta, T].
# NaN where a figure has no sample (a trial that ended at once).

int64 k                   # trial index
float64 x1_0              # rad: the joint angle at the trial's start; NaN when not known
float64 j                 # rad: J = max |eps1| over the trial (the constraint's figure, J < b_eps)
float64 max_e1            # rad: max |e1| over [t_delta, T]
float64 rms_e1            # rad: rms of e1 over [t_delta, T]
float64 max_e2            # rad/s: max |e2| over [t_delta, T]
float64 max_u             # V: max |u| over the trial
float64 tv_u              # V: total variation of u over the trial (sum of |u(i+1) - u(i)|)
bool constraint_ok        # J is finite and J < b_eps
string status             # ok, aborted, diverged, not_stored (the verdict's, in summary.json; the controller's on the topic)
string reason             # why the status is not ok ("" when ok)
int64 saturated           # samples whose valve command was clipped to the valves' range
string reference          # the name of the trial's reference trajectory
int64 filled_samples      # samples whose state did not come and was filled from the previous one
string weights            # the file the trial's learned weights were stored in ("" when none: summary.json leaves it out)

ControllerLoop[<=1] controller_loop   # the controller's loop figures (empty: none, e.g. pam_offline's trial)
Verdict[<=1] verdict                  # both sides of the verdict (empty on the topic: the verdict is the experiment's)
bool plant_loop_due                   # the plant's loop figures belong to this trial (a realtime trial of pam_experiment)
PlantLoop[<=1] plant_loop             # the plant's loop figures (empty while due: they were not heard)
float64 e1_at_missed_run              # rad: max |e1| over the longest missed run and the 50 samples after it; NaN when none missed (summary.json: loop.e1_at_missed_run)
