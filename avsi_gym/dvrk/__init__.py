"""Running the AVSI policies on a da Vinci Research Kit.

    arm.py        the arm interface in plain numpy types (no ROS, no PyKDL)
    crtk_ros1.py  that interface over CRTK topics through ROS 1 (rospy, imported lazily)
    safety.py     the safety layer between a policy and the arms (pure numpy)
    config.py     dvrk.yaml: calibration, limits, topics; validated on load
    fake_psm.py   a small fake PSM node obeying the CRTK protocol, for tests

Nothing here imports ROS at import time: ``import avsi_gym.dvrk.safety`` works
on a machine without ROS, and only connecting to an arm needs ``rospy``.
"""
