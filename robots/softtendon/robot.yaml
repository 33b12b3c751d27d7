# A tendon-driven continuum robot simulated in MuJoCo (backend: tendon,
# kinlearn/robots/tendon_robot.py): two sections of 120 mm (240 mm in all) of a NiTi rod,
# 3 pull-only tendons per section at 120 deg, the distal section's tendons routed through
# the proximal section's discs (the sections couple), mounted horizontally (gravity along
# the base frame's -x), a motion-capture tracker watching a marker on the distal disc.
# Controls: the six tendon displacements (m, pulled in). Units SI. See robots/softtendon/README.md.
name: softtendon
summary: tendon-driven continuum robot, 2 x 120 mm NiTi sections, 6 pull-only tendons (MuJoCo statics, gravity) + motion capture
backend: tendon
controls: [t1_1, t1_2, t1_3, t2_1, t2_2, t2_3]
units: m
revolute: false
limits:
  # the box around the feasible set (below): section 1's tendons move r * theta_max + the
  # common-mode band, section 2's run through section 1 too (r * 2 theta_max + band)
  lower: [-0.0080, -0.0080, -0.0080, -0.0155, -0.0155, -0.0155]
  upper: [0.0080, 0.0080, 0.0080, 0.0155, 0.0155, 0.0155]
  # our choice for small tendon drives (a 5 mm spool at 0.8 rad/s): 4 mm/s, full speed in
  # 0.1 s, full acceleration in 0.1 s
  velocity: [0.004, 0.004, 0.004, 0.004, 0.004, 0.004]
  acceleration: [0.04, 0.04, 0.04, 0.04, 0.04, 0.04]
  jerk: [0.4, 0.4, 0.4, 0.4, 0.4, 0.4]
# straight (no bend), each section's common mode in the middle of its band (0.75 mm)
home: [0.00025, 0.00025, 0.00025, 0.00025, 0.00025, 0.00025]
control_period: 0.01
sample_period: 0.1
noise:
  theta_sigma: 1.0e-6        # m, the drives' encoders (1 um of tendon)
  position_sigma: 1.0e-4     # m, tracker position noise (0.1 mm), as iiwa14-lab
  orientation_sigma: 1.0e-3  # rad, as iiwa14-lab
  drop_rate: 0.0             # the tracker's occlusions are in backend_options.tracker
  seed: 0
excitation:
  motions: 30
  samples_per_motion: 443
# The commands' feasible set (kinlearn/hal/feasible_set.py): per section the sum of its
# three displacements in a band (all three pulled: the servos would fight; all let out:
# slack) and its bend within the backbone's strain limit (NiTi, 0.6 % -> 1.2 rad per
# 120 mm section at 1.2 mm), as a 16-gon inside that circle. The tendon backend takes the
# geometry from here.
feasible_set:
  kind: tendon_sections
  rod_diameter: 0.0012       # m, NiTi rod
  tendon_radius: 0.006       # m, routing holes from the backbone axis
  pretension: 3.0            # N per tendon at zero displacement on the straight rod
  pull_only: true
  sections:
    - controls: [t1_1, t1_2, t1_3]
      length: 0.12
      tendon_angles_deg: [90.0, 210.0, 330.0]
      strain_limit: 0.006
      common_mode: [0.0, 0.0015]
    - controls: [t2_1, t2_2, t2_3]
      length: 0.12
      tendon_angles_deg: [30.0, 150.0, 270.0]
      strain_limit: 0.006
      common_mode: [0.0, 0.0015]
backend_options:
  links_per_section: 12      # 10 mm links, a 2-DOF bending joint each (k = E I / h)
  youngs_modulus: 6.0e+10    # Pa, NiTi (austenite)
  rod_density: 6450.0        # kg/m^3
  disc_mass: 0.0005          # kg, PLA spacer disc, 14 mm x 1.5 mm, every 10 mm
  end_disc_mass: 0.0015      # kg, aluminium end disc of a section (tendon terminations)
  tip_mass: 0.003            # kg, the marker body on the distal disc
  disc_radius: 0.007         # m
  damping: 0.03              # N m s/rad per hinge (the rod's and discs' losses)
  armature: 2.0e-6           # kg m^2 per hinge: mass scaling for the 2 ms step (statics unchanged)
  tendon_stiffness: 5000.0   # N/m, tendon + drive
  tendon_damping: 200.0      # N s/m
  max_tension: 30.0          # N, the drives' force limit
  timestep: 0.002            # s
  gravity: [-9.81, 0.0, 0.0] # m/s^2, base frame: mounted horizontally
  tracker:                   # the lab arm's motion capture (robots/iiwa14-lab), but a small
    frame: tracker           # marker body: 10 to 20 mm from the distal disc
    rate: 120.0
    clock_offset: 3.2
    clock_drift: 3.0e-5
    latency: 0.008
    latency_jitter: 0.002
    seed: 0
    base_distance: [1.5, 3.0]
    marker_offset: [0.01, 0.02]
    outlier_rate: 0.003
    outlier_distance: [0.02, 0.05]
    outlier_angle: [0.035, 0.17]
    gap_rate: 0.05
    gap_duration: [0.1, 1.0]
# Its kinematics are its settled shapes: collect holds every sample's command settle_time
# and labels only samples whose tip moved slower than tip_speed over the settled window (the
# hold's second quarter from the end; a tracker's noise of 0.1 mm puts about 4 mm/s on that
# estimate). Measured (tools/bench_tendon.py settle, one motion at the excitation's speed):
# the tip at the sample is 0.13 mm (median) from its settled shape after 0.05 s, 0.002 mm
# (p95 0.016, max 0.05) after 0.2 s, no better after 0.3 or 0.5 s.
quasi_static:
  settle_time: 0.2
  tip_speed: 0.02
