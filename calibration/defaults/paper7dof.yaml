robot: paper7dof
robot_identity:
  name: paper7dof
  controls:
  - joint1
  - joint2
  - joint3
  - joint4
  - joint5
  - joint6
  - joint7
  limits_hash: 162f5189dee65df1
theta_sigma:
- 9.61608504576839e-05
- 0.0001020611473605917
- 9.546213858613743e-05
- 9.521397604735677e-05
- 9.54077576129457e-05
- 9.693013502472729e-05
- 0.0001003818472952378
position_sigma:
- 0.0005193605439738462
- 0.0005154439965218224
- 0.0004976066692092875
rpy_sigma:
- 0.007134028398306665
- 0.005145540953982576
- 0.007379857032694429
samples: 400
drop_fraction: 0.008750000000000036
method: stationary hold at the activation pose, sample standard deviation
