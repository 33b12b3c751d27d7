robot: iiwa14-lab
robot_identity:
  name: iiwa14-lab
  controls:
  - joint1
  - joint2
  - joint3
  - joint4
  - joint5
  - joint6
  - joint7
  limits_hash: 6c8b666e27b3b7e2
theta_sigma:
- 4.7885915952865895e-05
- 5.086388805400382e-05
- 4.785088604656533e-05
- 4.749363733025568e-05
- 4.753704352327731e-05
- 4.844735964276804e-05
- 5.006829546978142e-05
position_sigma:
- 0.0001009405442267915
- 0.00010343731391626935
- 9.88987969318526e-05
rpy_sigma:
- 0.0010544808825981296
- 0.001023396116350119
- 0.0010556946446612155
rotation_sigma:
- 0.0010109846160696935
- 0.0010023203286396107
- 0.0010041150049694306
samples: 400
drop_fraction: 0.015208333333333268
method: stationary hold at the activation pose, robust sigma (1.4826 MAD) of every
  tracker frame (own-clock tracker)
