# Scenario C of docs/scenarios.md (paper VII-C): minimum-torque swing-up of a damped pendulum, GC against iLQR.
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
  # S is not given by the paper for this experiment: S = c diag(1/h_theta^2, 1/h_thetadot^2), h = (pi/5, 0.5)
  # the centre spacings, c = 1.8 chosen by measured average reward (docs/history.md, settings searches).
  precision: [[4.5594532639052, 0.0], [0.0, 7.2]]
  # This value has positive curvature of its own (the swing-up's decision boundaries), which the default
  # clamp would remove: a higher clamp, lighter curvature and Jacobian rows (docs/history.md has what each
  # buys).
  hessian_clamp: 30.0
  curvature_weight: 0.1
  jacobian_weight: 0.3
  # Then optimal trajectories from data starts, compared by return, as a trajectory library (docs/method.md 7).
  refine: {}
evaluation:
  starts: {low: [-3.141592653589793, -5.0], high: [9.42477796076938, 5.0], grid: [21, 21]}
methods:
  ilqr: {}   # one iLQR per start, zero initial torques; headline: the open-loop controls replayed
