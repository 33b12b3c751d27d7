# Regulation on the lab arm: poses relative to the model's pose at home (relative_to: home;
# positions in the marker's frame at home, m; RPY of the marker relative to its home
# orientation), in the tracker's frame, so they are reachable for any tracker placement.
robot: iiwa14-lab
description: 'regulation: 8 poses around home (x, y, z, roll, pitch, yaw)'
frame: tracker
relative_to: home
controlled: [x, y, z, roll, pitch, yaw]
tolerance: {position: 0.01, angle_deg: 5.0}
regulation:
  settle: 0.5
  on_unreachable: error
  targets:
  - {position: [0.08, 0.0, 0.0], rpy: [0.0, 0.0, 0.0]}
  - {position: [-0.08, 0.0, 0.0], rpy: [0.0, 0.0, 0.0]}
  - {position: [0.0, 0.08, 0.0], rpy: [0.0, 0.0, 0.0]}
  - {position: [0.0, -0.08, 0.0], rpy: [0.0, 0.0, 0.0]}
  - {position: [0.0, 0.0, 0.08], rpy: [0.0, 0.0, 0.0]}
  - {position: [0.0, 0.0, -0.08], rpy: [0.0, 0.0, 0.0]}
  - {position: [0.05, 0.05, 0.0], rpy: [0.15, -0.1, 0.2]}
  - {position: [-0.05, 0.0, 0.05], rpy: [-0.15, 0.1, -0.2]}
