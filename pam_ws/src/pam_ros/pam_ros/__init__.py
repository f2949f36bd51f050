"""pam_ros: the ROS shell helpers every pam_ws node uses: declared, validated parameters and the
nodes' main() (params), /diagnostics (diagnostics), per-run ROS domains (isolation)."""
