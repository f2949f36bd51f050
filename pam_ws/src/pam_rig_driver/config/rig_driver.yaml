# rig_driver_node parameters (docs/hardware-contract.md); the node's name is rig_driver.
rig_driver:
  ros__parameters:
    backend: serial_line
    port: /dev/ttyACM0
    baud: 1000000
    io_timeout_s: 0.005
    rate_hz: 1000.0
    preload_v: 2.5
    valve_v_min: 0.0
    valve_v_max: 10.0
    command_timeout_s: 0.1
    start_pose_rad: 0.7
    reset_timeout_s: 5.0
    realtime_priority: 0
