"""pam_bringup: start/stop of the three PAM nodes without launch, the pam_experiment command and the loop benchmark."""
