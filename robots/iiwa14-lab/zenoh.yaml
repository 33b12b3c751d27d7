# The iiwa14-lab behind a kinlearn Zenoh driver (another process), e.g.
#   kinlearn driver zenoh --robot iiwa14-lab --listen tcp/127.0.0.1:7447
# Same name, controls, limits and control period as robot.yaml, so the robot identity
# (and every dataset and model) matches. The driver forwards the motion-capture tracker's
# frames as they arrive (own stamps and frame numbers): pose_sensor says so.
name: iiwa14-lab
summary: the iiwa14-lab behind a Zenoh driver, its motion capture forwarded (loopback)
backend: zenoh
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
  # Drake's iiwa14 description
  acceleration: [8.57, 8.57, 8.74, 11.36, 12.23, 15.72, 15.72]
  # our choice: 10x the acceleration limit per second (as iiwa14)
  jerk: [85.7, 85.7, 87.4, 113.6, 122.3, 157.2, 157.2]
home: [0.0, 0.7853981633974483, 0.0, -1.5707963267948966, 0.0, 0.0, 0.0]
control_period: 0.005
sample_period: 0.1
excitation:
  motions: 30
  samples_per_motion: 443
collision_model: ../iiwa14/iiwa14.xml
backend_options:
  endpoint: tcp/127.0.0.1:7447   # loopback; another host needs allow_remote: true
  timeout: 0.25                  # s without state -> LinkLostError (executor stops)
  connect_timeout: 5.0
pose_sensor:
  backend: zenoh
  options:
    endpoint: tcp/127.0.0.1:7447
    frame: tracker               # the tracker's own world frame
    own_clock: true              # stamps on the tracker's clock, frame numbers as seq
    history: 512                 # frames kept (4 s at 120 Hz)
    timeout: 0.25
