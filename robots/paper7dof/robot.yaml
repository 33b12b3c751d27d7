# The generic 7-DOF arm of the AugNet authors' code (FACTS.md), simulated in MuJoCo.
# Standard DH rows [d, theta offset, a, alpha]: d = (0.5, 0, 0.5, 0, 0.5, 0, 0.125) m,
# theta offset = (pi, pi, 0, pi, 0, pi, 0), a = 0, alpha = (pi/2 x 6, 0); 1.625 m long.
# Units are SI: rad, rad/s, rad/s^2, rad/s^3; degrees are given in the comments.
name: paper7dof
summary: the AugNet paper's generic 7-DOF arm, 1.625 m (MuJoCo, standard-DH model)
backend: mujoco
controls: [joint1, joint2, joint3, joint4, joint5, joint6, joint7]
units: rad
revolute: true
limits:
  # +-180 deg (joint 1) and +-120 deg (joints 2-7), as in the authors' code
  lower: [-3.141592653589793, -2.0943951023931953, -2.0943951023931953, -2.0943951023931953,
          -2.0943951023931953, -2.0943951023931953, -2.0943951023931953]
  upper: [3.141592653589793, 2.0943951023931953, 2.0943951023931953, 2.0943951023931953,
          2.0943951023931953, 2.0943951023931953, 2.0943951023931953]
  # The paper publishes no rate limits: these are the iiwa14's (see robots/iiwa14/robot.yaml).
  # 85, 85, 100, 75, 130, 135, 135 deg/s
  velocity: [1.4835298641951802, 1.4835298641951802, 1.7453292519943295, 1.3089969389957472,
             2.2689280275926285, 2.356194490192345, 2.356194490192345]
  # the iiwa14's (Drake's values), rad/s^2
  acceleration: [8.57, 8.57, 8.74, 11.36, 12.23, 15.72, 15.72]
  # the iiwa14's (our choice there: 10x acceleration per second), rad/s^3
  jerk: [85.7, 85.7, 87.4, 113.6, 122.3, 157.2, 157.2]
# q = 0 is fully stretched upwards (singular). Home = (0, 45, 0, -90, 0, -90, 0) deg:
# tip at (0.795, 0, 0.588) m, RPY (0, 45, 0) deg, smallest singular value of the
# 6x7 geometric Jacobian 0.29 (among the best of the 45/90-degree candidates).
home: [0.0, 0.7853981633974483, 0.0, -1.5707963267948966, 0.0, -1.5707963267948966, 0.0]
# 5 ms, as the iiwa14 (KUKA FRI takes 1 to 10 ms).
control_period: 0.005
sample_period: 0.1
noise:
  theta_sigma: 1.0e-4        # rad
  position_sigma: 5.0e-4     # m
  orientation_sigma: 0.005   # rad, per axis of a random small rotation
  drop_rate: 0.005
  seed: 0
excitation:
  motions: 30
  samples_per_motion: 443
collision_model: paper7dof.xml
backend_options:
  model: paper7dof.xml
  tip_site: tip
  tool_offset: [0.0, 0.0, 0.0]
  mode: kinematic
