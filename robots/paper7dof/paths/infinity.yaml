# The paper's path-tracking task on its generic 7-DOF arm (1.625 m): an infinity-shaped
# path, 100 samples, position + RPY, constant orientation (that of the home pose).
robot: paper7dof
description: infinity path, position + RPY, constant orientation
controlled: [x, y, z, roll, pitch, yaw]
tolerance: {position: 0.005, angle_deg: 2.0}
path:
  duration: 10.0
  samples: 100
  timing: smooth
  generator:
    type: infinity
    centre: [0.8, 0.0, 0.6]
    size: [0.5, 0.25]
    plane: yz
    rpy: [0.0, 0.785398, 0.0]
