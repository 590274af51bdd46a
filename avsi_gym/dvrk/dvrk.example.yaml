# dvrk.yaml: the calibration, limits and topics of one dVRK set-up for avsi-dvrk.
# SI units throughout: metres, radians, seconds. Every key is checked on load;
# an unknown or misspelt key is an error, never ignored. Copy this file and
# replace every number with your own set-up's measurements.

ros:
  version: 1                  # 1: ROS 1 (rospy, a master); 2: ROS 2 over DDS (Cyclone DDS, no rclpy needed;
                              # pip install -e '.[ros2]'); avsi-dvrk check/run --ros 2 overrides it
  master_uri: null            # ROS 1 only. null: use $ROS_MASTER_URI (e.g. http://127.0.0.1:11311)
  # domain_id: 0              # ROS 2 only: the DDS domain (default: $ROS_DOMAIN_ID, else 0)
  # localhost_only: false     # ROS 2 only: discovery and traffic on 127.0.0.1 (default: as
                              # $ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST says)
  connect_timeout_s: 5.0      # give up on the master and on each arm after this long
  clock_topic: null           # null on a robot (the wall clock); the sim-server's config names its
                              # rosgraph_msgs/Clock topic, so the run ticks on simulated time
  sim_namespace: null         # null on a robot; the sim-server's config names its /avsi_sim, where
                              # each run asks for a fresh episode before it starts

control:
  rate_hz: 10.0               # policy -> safety -> arms rate
  stale_after_s: 0.05         # refuse every command when an arm's measured_cp is older (5 periods at 100 Hz)

arms:
  psm1:                       # holds and dilates the rim
    namespace: /PSM1          # CRTK namespace of dVRK 2.x
    cp_type: PoseStamped      # TransformStamped for dVRK releases before 2.2
    topics: {}                # renames, relative to namespace unless absolute, e.g.
                              #   {measured_cp: position_cartesian_current, hold: null}
                              # keys: measured_cp setpoint_cp operating_state state_command move_cp
                              #   servo_cp jaw_measured_js jaw_move_jp jaw_servo_jp hold measured_cf
                              #   operating_state_type string_stamped_type
    workspace:                # box of the tool tip in PSM1's base frame (its measured_cp frame), m
      min: [-0.08, -0.08, -0.20]
      max: [0.08, 0.08, -0.03]
    max_step_m: 0.005         # no command further than this from the measured tip
    max_step_rad: 0.17        # ... nor rotated more than this (10 deg)
    max_speed_m_s: 0.05       # between consecutive commands (the envs move at 0.025 m/s)
    max_angular_speed_rad_s: 1.0
    jaw_min_rad: -0.349       # -20 deg: dvrk_python's closed (squeezing) jaw
    jaw_max_rad: 1.047        # 60 deg: dvrk_python's open jaw
  psm2:                       # inserts the shunt
    namespace: /PSM2
    cp_type: PoseStamped
    workspace:
      min: [-0.08, -0.08, -0.20]
      max: [0.08, 0.08, -0.03]
    max_step_m: 0.005
    max_step_rad: 0.17
    max_speed_m_s: 0.05
    max_angular_speed_rad_s: 1.0
    jaw_min_rad: -0.349
    jaw_max_rad: 1.047

task:
  shunt_od_m: 0.008           # outer diameter of the shunt held by PSM2 (the envs' shunt_od_mm / 1000)
  time_limit_s: 30.0          # the trial ends (arms held) after this long, as the envs' time limit

calibration:
  # The camera in the world frame the policies were trained in: z up from the
  # table (as the simulator's world), x/y on the table. p_world = T_world_cam @ p_cam.
  # Checked on load: the camera must be above the origin, looking down.
  T_world_cam:
    - [1.0, 0.0, 0.0, 0.0]
    - [0.0, -0.766044, 0.642788, -0.321394]
    - [0.0, -0.642788, -0.766044, 0.443022]
    - [0.0, 0.0, 0.0, 1.0]
  # Each arm's base frame in the camera frame (OpenCV axes: x right, y down,
  # z forward): p_cam = T_cam_psm1 @ p_psm1. From a hand-eye calibration.
  T_cam_psm1:
    - [1.0, 0.0, 0.0, 0.10]
    - [0.0, 1.0, 0.0, 0.00]
    - [0.0, 0.0, 1.0, 0.55]
    - [0.0, 0.0, 0.0, 1.0]
  T_cam_psm2:
    - [1.0, 0.0, 0.0, -0.10]
    - [0.0, 1.0, 0.0, 0.00]
    - [0.0, 0.0, 1.0, 0.55]
    - [0.0, 0.0, 0.0, 1.0]

camera:
  backend: ros                # ros | realsense | zivid | replay
  rgb_topic: /camera/color/image_raw
  depth_topic: /camera/aligned_depth_to_color/image_raw
  camera_info_topic: /camera/color/camera_info
  depth_scale_m: 0.001        # metres per depth unit of a 16UC1 image (1 mm); ignored for 32FC1
  timeout_s: 2.0

fixed_points:
  mode: fixed                 # the holders' grip points, measured once (detection: not yet)
  positions_cam:              # camera frame, m
    - [-0.012, 0.004, 0.50]
    - [0.012, 0.004, 0.50]
