"""Reference trajectories: (74)-(75) and user sets (no ROS)."""
