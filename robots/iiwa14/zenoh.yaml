# The iiwa14 behind a kinlearn Zenoh driver (another process), e.g.
#   kinlearn driver zenoh --robot iiwa14 --listen tcp/127.0.0.1:7447
# Same name, controls, limits and control period as robot.yaml, so the robot identity
# (and every dataset and model) matches; the driver checks it before activation.
# Measurement noise is the driver's (its simulated robot's), not set here.
name: iiwa14
summary: KUKA LBR iiwa 14 R820 behind a Zenoh driver (loopback by default)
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
  endpoint: tcp/127.0.0.1:7447   # loopback; another host needs allow_remote: true
  timeout: 0.25                  # s without state -> LinkLostError (executor stops)
  connect_timeout: 5.0
  # TLS + user/password (see drivers/zenoh_config.py):
  # endpoint: tls/127.0.0.1:7447
  # tls: {root_ca_certificate: /path/ca.pem}
  # auth: {user: kinlearn, password: change-me}
