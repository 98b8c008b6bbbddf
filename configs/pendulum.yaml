# Scenario C of SCENARIOS.md (paper VII-C): minimum-torque swing-up of a damped pendulum, GC against iLQR.
name: pendulum
seed: 0
problem:
  system: pendulum
  inertia: 1.0          # M
  mass: 1.0             # m
  length: 1.0           # l
  gravity: 9.81         # g
  friction: 0.4         # nu
  control_cost: 1.0     # q: cost 1/2 tau^2
  goal_angle: 3.141592653589793   # theta = pi is upright; no angle wrapping
  angle_weight: 5.0     # terminal reward -5 (pi - theta)^2 - thetadot^2 (the paper's + is a typo)
  speed_weight: 1.0
  horizon: 2.0
  dt: 0.01
  discount: null
solver:
  # 21x21 centres = collocation points = start states over theta in [-pi, 3 pi], thetadot in [-5, 5].
  centres: {low: [-3.141592653589793, -5.0], high: [9.42477796076938, 5.0], grid: [21, 21]}
  # S is not given by the paper for this experiment. S = c diag(1/h_theta^2, 1/h_thetadot^2) with the grid
  # spacings h = (pi/5, 0.5), chosen by measured average reward: c = 1.2, 1.4, 1.6, 1.8, 2.0 gave
  # -17.99, -16.96, -16.27, -16.65, -17.62 (with the stabilisation below). c = 1.6:
  precision: [[4.052847345693511, 0.0], [0.0, 6.4]]
  # Stabilisation, chosen by measured average reward (README of issue 4's note / the report): the default
  # clamp of 1 on the target Hessian removes the positive curvature this value genuinely has (-35.0 at c = 0.8);
  # clamp 30 with curvature rows at 0.1 gave -16.27; no clamp, or curvature 0, diverges.
  hessian_clamp: 30.0
  curvature_weight: 0.1
evaluation:
  starts: {low: [-3.141592653589793, -5.0], high: [9.42477796076938, 5.0], grid: [21, 21]}
methods:
  ilqr: {}   # one iLQR per start, zero initial torques; headline: the open-loop controls replayed
