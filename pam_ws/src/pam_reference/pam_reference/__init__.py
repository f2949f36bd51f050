"""pam_reference: iteration-dependent reference trajectories and the trial-lifecycle node."""
