"""pam_core: the ROS-free core of pam_ws (no rclpy import anywhere below this folder).

- ``pam_core.plant``: the PAM joint (1)-(6) and its simulator (RK4, ZOH).
- ``pam_core.reference``: the references (74)-(75) and user sets.
- ``pam_core.ilc``: error tracking (29)-(30), the RBF network, the controllers (barrier (40)-(46),
  barrier_rim, PD-ILC (76), PID (77)), the trial record, safety rules, the weight store, replay.
- ``pam_core.mathops`` / ``actuation`` / ``params`` / ``loop_stats``: maths over one or many lanes,
  the valve map (1), the parameter-table entry, loop figures.
"""
