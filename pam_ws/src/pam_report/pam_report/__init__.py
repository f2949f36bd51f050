"""pam_report: figures, HTML report, rosbag2 recording and reading."""
