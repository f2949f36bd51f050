# plant_node for the paper's Section VI set-up (pam_core.plant.model defaults, printed units).
# plant_node --ros-args --params-file share/pam_plant/config/plant_paper.yaml
plant_node:
  ros__parameters:
    mode: realtime            # or lockstep (/clock from the plant; other nodes use_sim_time)
    rate_hz: 1000.0
    seed: 0
    substeps: 1
    backend: sim
    start_pose_rad: 0.7       # x1(0) = 0.7 + 0.1 rand
    x1_0_spread: 0.1
    units: paper
    delta_0: 0.09
    lambda_1: 1.0
    lambda_2: 1.5
    lambda_3: 4.0
    lambda_4: 1.8
    delta_u: 1.0
    eps_0: 0.5
    b_v: 2.0
    r: 4.0
    l0: 20.0
    u_o: 2.5
    J: 10.0
    a_sin: 0.5                # d_s = 0.5 sin(x1) x2 + 0.1 sgn(x1 x2) + 0.2 rand
    a_sgn: 0.1
    a_rand: 0.2
    use_sin: true
    use_sgn: true
    use_rand: true
    valve_v_min: -20.0
    valve_v_max: 25.0
