# The paper's second real-arm test on the iiwa14: a square path with varying yaw
# (the flange points down and turns +-0.5 rad about the vertical along the way).
# The corners are sharp: the Ruckig smoother rounds them within the joint limits and
# reports how far its commands deviate from the IK solution there.
robot: iiwa14
description: square path in a horizontal plane, yaw varying by +-0.5 rad
controlled: [x, y, z, roll, pitch, yaw]
tolerance: {position: 0.005, angle_deg: 2.0}
path:
  duration: 12.0
  samples: 100
  timing: smooth
  generator:
    type: square
    centre: [0.55, 0.0, 0.40]
    side: 0.3
    plane: xy
    rpy: [3.141593, 0.0, 3.141593]
    rpy_amplitude: [0.0, 0.0, 0.5]
