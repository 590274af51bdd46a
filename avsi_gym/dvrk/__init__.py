"""Running the AVSI policies on a da Vinci Research Kit.

    arm.py          the arm interface in plain numpy types (no ROS, no PyKDL)
    crtk_ros1.py    that interface over CRTK topics through ROS 1 (rospy, imported lazily)
    safety.py       the safety layer between a policy and the arms (pure numpy)
    config.py       dvrk.yaml: calibration, limits, topics, task; validated on load
    clock.py        the run's clock: the wall clock, or the sim-server's simulated time
    camera.py       RGBD cameras: RealSense, Zivid, ROS image topics, replay
    observation.py  the envs' observation and action semantics through the calibration
    runner.py       one trial: camera -> perception -> policy -> safety -> arms, logged
    check.py        ``avsi-dvrk check``: report arms, camera, calibration; move nothing
    replay.py       ``avsi-dvrk replay``: a run folder's summary and overview image
    sim_server.py   ``avsi-dvrk sim-server``: PSM1, PSM2 and a camera served from the simulator
    fake_psm.py     a small fake PSM node obeying the CRTK protocol, for tests

Nothing here imports ROS, a camera SDK or ``policies`` at import time: the
policy-loading command line is the top-level ``deploy`` package (``avsi-dvrk``).
"""
