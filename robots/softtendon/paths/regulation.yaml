# Regulation on softtendon: 30 settled tip positions (x, y, z, in the tracker's frame, m),
# each reached from home by IK on the model, then executed one after the other, held
# `settle` s each (longer than the robot's settle time, so the pose at the end is settled).
# Made by tools/make_example_paths.py (seed 0): the ground truth's settled tip at random
# commands inside 80% of the feasible set (reachable by construction).
robot: softtendon
description: 'regulation: 30 settled tip positions (x, y, z)'
frame: tracker
controlled: [x, y, z]
tolerance: {position: 0.002, angle_deg: 90.0}
regulation:
  settle: 1.0
  on_unreachable: run
  targets:
  - position: [0.691372, -1.763933, 1.372355]
  - position: [0.508948, -1.758215, 1.224267]
  - position: [0.571351, -1.838116, 1.244962]
  - position: [0.594174, -1.714868, 1.363545]
  - position: [0.516269, -1.737083, 1.137303]
  - position: [0.505952, -1.677059, 1.207685]
  - position: [0.534508, -1.653615, 1.303461]
  - position: [0.51211, -1.650831, 1.150472]
  - position: [0.584648, -1.602994, 1.325439]
  - position: [0.562467, -1.837061, 1.225014]
  - position: [0.54502, -1.806829, 1.249139]
  - position: [0.590927, -1.859258, 1.213207]
  - position: [0.567562, -1.710077, 1.342784]
  - position: [0.581177, -1.793825, 1.314088]
  - position: [0.578629, -1.618206, 1.325727]
  - position: [0.527176, -1.733369, 1.276121]
  - position: [0.571831, -1.759201, 1.331422]
  - position: [0.564745, -1.845154, 1.202895]
  - position: [0.504692, -1.751545, 1.203564]
  - position: [0.518042, -1.769245, 1.230654]
  - position: [0.599003, -1.756779, 1.354432]
  - position: [0.507315, -1.72539, 1.240506]
  - position: [0.526324, -1.798542, 1.21117]
  - position: [0.614554, -1.82412, 1.311442]
  - position: [0.615127, -1.765113, 1.359757]
  - position: [0.53273, -1.755341, 1.287417]
  - position: [0.633749, -1.740011, 1.373613]
  - position: [0.58424, -1.837178, 1.267049]
  - position: [0.672865, -1.792383, 1.353561]
  - position: [0.583519, -1.854856, 1.230743]
