# The infinity path on the lab arm, in the tracker's frame (the frame the model learned
# in), placed relative to the model's pose at home (relative_to: home): positions are in the
# marker's frame at home, so the path is where the robot is for any tracker placement.
# A lemniscate of Gerono through the home pose, 0.2 m x 0.1 m, the home orientation kept.
# Run: kinlearn execute robots/iiwa14-lab/paths/infinity.yaml --model models/iiwa14-lab
robot: iiwa14-lab
description: infinity path relative to home, position + RPY, constant orientation
frame: tracker
relative_to: home
controlled: [x, y, z, roll, pitch, yaw]
tolerance: {position: 0.02, angle_deg: 5.0}   # IK residual allowed on the learned model
path:
  duration: 10.0
  samples: 100
  timing: smooth
  generator:
    type: infinity
    centre: [0.0, 0.0, 0.0]
    size: [0.2, 0.1]
    plane: yz
    rpy: [0.0, 0.0, 0.0]
