# The iiwa14 as per-joint motor controllers on a CAN bus (python-can), e.g.
#   kinlearn driver can --robot iiwa14 --interface serial --channel /dev/pts/N
# with this side on the other end of a socat pty pair. Real hardware: interface
# socketcan, channel can0. Joint state over CAN; the tip pose from the tracker over Zenoh.
# Bus load at the 5 ms control period on classic CAN 1 Mbit/s: see drivers/can_protocol.py.
name: iiwa14
summary: KUKA LBR iiwa 14 R820 as CAN motor controllers (+ Zenoh tip tracker)
backend: can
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
  interface: socketcan           # serial over a socat pty on machines without SocketCAN
  channel: can0
  bitrate: 1000000
  fd: false
  node_ids: [1, 2, 3, 4, 5, 6, 7]
  timeout: 0.25                  # s without status -> LinkLostError
pose_sensor:
  backend: zenoh
  options:
    endpoint: tcp/127.0.0.1:7448
    timeout: 0.25
