"""pam_hardware: the plant side, ROS-free: the device backend interface (backend), every
plant-side duty over a backend (plant_side.PlantSide), the backends (sim_backend, serial_line,
faults), the line protocol and the fake device on a pty."""
