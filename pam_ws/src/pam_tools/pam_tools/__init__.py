"""pam_tools: tools for a running stack (pam_ros2, pam_topic)."""
