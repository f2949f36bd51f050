"""pam_offline: plant + reference + controller over N trials with no ROS, on the same core code
the nodes run."""
