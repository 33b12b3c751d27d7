# A simulated 3-segment constant-curvature soft robot, 80 mm in all (the paper's soft robot).
# Controls per segment k: bending angle rho_k (rad, signed) and bending-plane angle psi_k
# (rad; the paper's "twist"). Segment transform, twist-free: Rz(psi) Ry(rho) Rz(-psi);
# position l/rho * [cos psi (1 - cos rho), sin psi (1 - cos rho), sin rho] (series at rho -> 0).
# Straight (all rho = 0): tip at (0, 0, 0.08) m. See robots/soft3cc/README.md.
name: soft3cc
summary: 3-segment constant-curvature soft robot, 80 mm (closed form; MuJoCo chain for rendering)
backend: constant_curvature
controls: [rho1, psi1, rho2, psi2, rho3, psi3]
units: rad
revolute: true
limits:
  # rho in [-90, 90] deg per segment (signed bend); psi in [-90, 90] deg (bending plane).
  # (rho, psi) and (-rho, psi + 180 deg) are the same bend, so these cover every direction.
  lower: [-1.5707963267948966, -1.5707963267948966, -1.5707963267948966, -1.5707963267948966,
          -1.5707963267948966, -1.5707963267948966]
  upper: [1.5707963267948966, 1.5707963267948966, 1.5707963267948966, 1.5707963267948966,
          1.5707963267948966, 1.5707963267948966]
  # Our choice (no published actuator): 2 rad/s (115 deg/s), 10 rad/s^2, 100 rad/s^3
  # (full acceleration in 0.1 s), the same for every control.
  velocity: [2.0, 2.0, 2.0, 2.0, 2.0, 2.0]
  acceleration: [10.0, 10.0, 10.0, 10.0, 10.0, 10.0]
  jerk: [100.0, 100.0, 100.0, 100.0, 100.0, 100.0]
# Gently bent, not straight: at rho = 0 every psi column of the Jacobian vanishes.
# rho = 0.4 rad (22.9 deg) per segment, psi = (0, 60, -60) deg: tip about (34.7, 8.9, 68.8) mm.
home: [0.4, 0.0, 0.4, 1.0471975511965976, 0.4, -1.0471975511965976]
# 10 ms: soft-robot actuators (tendon motors, valves) are slower than an arm's joints,
# and 100 Hz keeps each step well resolved; the arms use 5 ms (KUKA FRI takes 1 to 10 ms).
control_period: 0.01
sample_period: 0.1
noise:
  theta_sigma: 1.0e-3        # rad, actuator/encoder noise on rho and psi
  position_sigma: 1.0e-4     # m, tracker position noise (0.1 mm)
  orientation_sigma: 0.005   # rad, per axis of a random small rotation
  drop_rate: 0.005           # 0.5 % of samples dropped
  seed: 0
# The chain model (kinlearn.model.chain.net) needs two hints here. A segment is
# Rz(psi) A(rho) Rz(-psi): psi acts on both sides of rho, so psi drives two cores
# (chain_order psi, rho, psi; the rotation is then exact at rank 3, tests/model/test_chain_net.py),
# and the position's (1 - cos rho)/rho needs second harmonics of rho (max. error 0.3 mm
# per segment at 2, 1.9 mm at 1). Whole motions of another seed held out, 20 training
# motions, AugNet, 12,000 steps (tools/fit_scaling.py): rho, psi once each, 2 harmonics
# 1.43 mm / 4.9 deg (its own training rows 0.77 mm / 2.3 deg: the form, not the data);
# psi, rho, psi 0.21 mm / 0.67 deg (training rows 0.11 mm / 0.25 deg) at rank 16,
# 0.31 mm / 0.59 deg at rank 8 (the default preset's rank 4 is an arm's).
model_hints:
  chain_rank: 16
  chain_harmonics: 2
  chain_order: [psi1, rho1, psi1, psi2, rho2, psi2, psi3, rho3, psi3]
excitation:
  motions: 20
  samples_per_motion: 443
backend_options:
  segment_lengths: [0.02666666666666667, 0.02666666666666667, 0.02666666666666667]  # m
  pieces_per_segment: 8      # links per segment in the MuJoCo scene (rendering only)
