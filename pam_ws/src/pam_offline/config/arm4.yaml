# A 4-joint PAM arm (docs/arm.md): four of the paper's joints (1)-(6), each its own antagonistic
# pair, with plant parameters around Section VI's (inertia and damping falling from shoulder to
# wrist, a smaller pulley and shorter muscles at the wrist), a light spring-damper between
# neighbouring joints (an assumption the paper does not make) and per-joint references, each
# alternating two cosines like (74) and within the joint's reach.
#   pam_offline --config pam_ws/install/pam_offline/share/pam_offline/config/arm4.yaml --out DIR
trial: {rate_hz: 1000.0, T: 7.0, t_delta: 1.0, b_eps: 0.15}
controller: {name: barrier}
trials: 30
seed: 0
arm: {coupling_stiffness: 0.5, coupling_damping: 0.05}
joints:
  - name: shoulder                   # Section VI's joint, a heavier link
    plant: {J: 14.0, b_v: 2.5}
    trajectories: paper               # (74): 0.5 cos(0.4 pi t), cos(0.2 pi t)
  - name: upper_arm
    plant: {J: 12.0, b_v: 2.2}
    simulation: {start_pose_rad: 0.55}
    trajectories:
      trajectories:
        - {type: sinusoids, name: upper_even, terms: [{amplitude: 0.4, frequency_hz: 0.2}]}
        - {type: sinusoids, name: upper_odd, terms: [{amplitude: 0.8, frequency_hz: 0.1}]}
  - name: elbow
    plant: {J: 9.0, b_v: 1.8, delta_0: 0.1}
    trajectories:
      trajectories:
        - {type: sinusoids, name: elbow_even, terms: [{amplitude: 0.6, frequency_hz: 0.2}]}
        - {type: sinusoids, name: elbow_odd, terms: [{amplitude: 0.9, frequency_hz: 0.1}]}
  - name: wrist
    plant: {J: 6.0, b_v: 1.2, r: 3.0, l0: 16.0}
    simulation: {start_pose_rad: 0.4}
    trajectories:
      trajectories:
        - {type: sinusoids, name: wrist_even, terms: [{amplitude: 0.3, frequency_hz: 0.3}]}
        - {type: sinusoids, name: wrist_odd, terms: [{amplitude: 0.6, frequency_hz: 0.15}]}
