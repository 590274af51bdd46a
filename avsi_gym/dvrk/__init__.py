"""Running the AVSI policies on a da Vinci Research Kit.

    arm.py          the arm interface in plain numpy types (no ROS, no PyKDL)
    crtk.py         that interface over CRTK topics (the arm client, and the robot side the simulators serve)
    ros.py          one publish/subscribe interface for ROS 1 and ROS 2 (a Bus), and its quality-of-service kinds
    ros1.py         ROS 1 through rospy and its master (rospy imported lazily)
    ros2.py         ROS 2 through Cyclone DDS, the wire protocol rclpy nodes speak (cyclonedds imported lazily)
    ros2_msgs.py    the ROS 2 messages used here, as DDS types laid out as ROS 2's
    ros_master.py   start and stop a ROS 1 master on loopback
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
