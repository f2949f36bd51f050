"""pam_common: ROS-free pieces shared by every pam_ws package (no rclpy import here)."""
