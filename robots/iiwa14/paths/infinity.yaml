# The paper's path-tracking task on the simulated iiwa14: an infinity-shaped path
# (lemniscate of Gerono) in a vertical plane in front of the robot, 100 samples,
# constant orientation (flange pointing down), all six pose components controlled.
# Run: kinlearn execute robots/iiwa14/paths/infinity.yaml --model models/iiwa14-augnet --plot
robot: iiwa14
description: infinity path, position + RPY, constant orientation
controlled: [x, y, z, roll, pitch, yaw]
tolerance: {position: 0.02, angle_deg: 5.0}   # IK residual allowed on the learned model
path:
  duration: 10.0            # s (slowed further if the joint limits need it; reported)
  samples: 100
  timing: smooth            # starts and ends at rest
  generator:
    type: infinity
    centre: [0.55, 0.0, 0.45]
    size: [0.4, 0.2]        # m: 0.4 m wide (y), 0.2 m high (z)
    plane: yz
    rpy: [3.141593, 0.0, 3.141593]
