# The iiwa14 as a ros2_control arm on a ROS 2 (Jazzy/Kilted) graph over rmw_zenoh, no ROS
# installed here: kinlearn joins through the Zenoh router (rmw_zenohd) as node `kinlearn`,
# reads /joint_states and streams Float64MultiArray to a forward_command_controller; the
# tip pose is a PoseStamped (vrpn_mocap). Simulated side for tests and demos:
#   kinlearn driver router --listen tcp/127.0.0.1:7447
#   kinlearn driver ros2 --robot iiwa14 --router tcp/127.0.0.1:7447
# Same name, controls, limits and control period as robot.yaml, so the robot identity
# (and every dataset and model) matches. See drivers/README.md for a real system.
name: iiwa14
summary: KUKA LBR iiwa 14 R820 as a ros2_control arm over rmw_zenoh (loopback by default)
backend: ros2
controls: [joint1, joint2, joint3, joint4, joint5, joint6, joint7]
units: rad
revolute: true
limits:
  # +-170, +-120, +-170, +-120, +-170, +-120, +-175 deg (KUKA specification)
  lower: [-2.9670597283903604, -2.0943951023931953, -2.9670597283903604, -2.0943951023931953,
          -2.9670597283903604, -2.0943951023931953, -3.0543261909900767]
  upper: [2.9670597283903604, 2.0943951023931953, 2.9670597283903604, 2.0943951023931953,
          2.9670597283903604, 2.0943951023931953, 3.0543261909900767]
  # 85, 85, 100, 75, 130, 135, 135 deg/s (KUKA specification)
  velocity: [1.4835298641951802, 1.4835298641951802, 1.7453292519943295, 1.3089969389957472,
             2.2689280275926285, 2.356194490192345, 2.356194490192345]
  # 491, 491, 501, 651, 701, 901, 901 deg/s^2 (the values of Drake's iiwa14 description)
  acceleration: [8.57, 8.57, 8.74, 11.36, 12.23, 15.72, 15.72]
  # Our choice (KUKA publishes none): 10x the acceleration limit per second, i.e. full
  # acceleration is reached in 0.1 s. 4910, 4910, 5008, 6509, 7007, 9007, 9007 deg/s^3.
  jerk: [85.7, 85.7, 87.4, 113.6, 122.3, 157.2, 157.2]
# (0, 45, 0, -90, 0, 0, 0) deg: elbow bent, flange at about (0.669, 0, 0.285) m pointing down-forward.
home: [0.0, 0.7853981633974483, 0.0, -1.5707963267948966, 0.0, 0.0, 0.0]
# 5 ms: KUKA FRI takes cyclic commands at 1 to 10 ms; 5 ms is a common FRI setting.
control_period: 0.005
# Dataset sampling (the paper's 100 ms), a whole multiple of the control period.
sample_period: 0.1
excitation:
  motions: 30
  samples_per_motion: 443
collision_model: iiwa14.xml
backend_options:
  endpoint: tcp/127.0.0.1:7447   # the router (rmw_zenohd); another host needs allow_remote: true
  mode: client                   # all traffic through the router; `peer`: direct, as rmw_zenoh
  domain_id: 0                   # ROS_DOMAIN_ID
  node: kinlearn
  joint_states: /joint_states
  controller: forward_position_controller   # commands on /forward_position_controller/commands
  # ROS joint name of each control above, and the controller's `joints` parameter order:
  joint_names: [joint1, joint2, joint3, joint4, joint5, joint6, joint7]
  controller_joints: [joint1, joint2, joint3, joint4, joint5, joint6, joint7]
  joint_states_qos: {reliability: reliable, history: keep_last, depth: 10}
  commands_qos: {reliability: reliable, history: keep_last, depth: 10}
  tracker:
    topic: /vrpn_mocap/iiwa14/pose
    frame_id: base      # the simulated arm's tracker measures in the robot base; a lab's
                        # mocap: its frame (vrpn_mocap: world) and own_clock: true
    qos: {reliability: best_effort, history: keep_last, depth: 10}
  timeout: 0.25                  # s without JointState -> LinkLostError (executor stops)
  connect_timeout: 5.0
  # TLS + user/password to the router (see drivers/README.md):
  # endpoint: tls/127.0.0.1:7447
  # tls: {root_ca_certificate: /path/ca.pem}
  # auth: {user: kinlearn, password: change-me}
