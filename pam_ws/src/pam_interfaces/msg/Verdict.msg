# Both sides of the one verdict on a trial (pam_core.trial_lifecycle.trial_verdict): what the
# controller's summary said and how the lifecycle ended the trial. Nested in TrialSummary.

string controller_status   # the controller's own status (ok, aborted, diverged, not_stored); "" when no summary came
string controller_reason   # the controller's reason ("" when none)
string lifecycle_status    # the phase that ended the trial (ended, aborted); "" when its end was not heard
string lifecycle_reason    # the lifecycle's reason ("" when none)
