# The paper's path-tracking task on the simulated soft robot (3 constant-curvature
# segments, 80 mm): an infinity-shaped path in the horizontal plane, 300 samples,
# tip x and y only (z and the orientation are left free, as in the paper).
robot: soft3cc
description: infinity path, x and y only
controlled: [x, y]
tolerance: {position: 0.0005, angle_deg: 5.0}
path:
  duration: 15.0
  samples: 300
  timing: smooth
  generator:
    type: infinity
    centre: [0.02, 0.0, 0.07]   # z is not controlled
    size: [0.04, 0.02]          # m: 40 mm along x, 20 mm along y
    plane: xy
