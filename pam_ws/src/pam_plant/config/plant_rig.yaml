# plant_node on a rig through the serial line template (docs/hardware-contract.md):
# plant_node --ros-args --params-file share/pam_plant/config/plant_rig.yaml -p port:=/dev/ttyACM0
plant_node:
  ros__parameters:
    backend: serial_line
    port: /dev/ttyACM0
    baud: 1000000
    io_timeout_s: 0.005
    mode: realtime            # a real joint cannot wait: lockstep is the simulator's
    rate_hz: 1000.0
    u_o: 2.5                  # the preload voltage: must equal the device's (checked at start)
    valve_v_min: 0.0
    valve_v_max: 10.0
    command_timeout_s: 0.1
    start_pose_rad: 0.7
    reset_timeout_s: 5.0
    start_hold_s: 0.05        # the pose held this long after homing before the trial's sample 0
    realtime_priority: 0
