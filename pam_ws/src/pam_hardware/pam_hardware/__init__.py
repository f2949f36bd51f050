"""pam_hardware: the device side of the plant, ROS-free: the backend interface, the serial line
protocol and its backend, the fake device on a pty."""
