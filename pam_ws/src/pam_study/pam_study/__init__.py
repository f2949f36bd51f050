"""pam_study: studies over seeds and parameters on the batch/kernel path (no ROS)."""
