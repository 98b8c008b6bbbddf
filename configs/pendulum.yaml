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
  # S is not given by the paper for this experiment: S = c diag(1/h_theta^2, 1/h_thetadot^2), h = (pi/5, 0.5)
  # the centre spacings, chosen by measured average reward (benchmarks/pendulum_settings.py) with the settings
  # below: c = 1.2, 1.4, 1.6, 1.8, 2.0, 2.2, 2.4 gave -17.03, -16.41, -15.92, -15.39, -15.33, -16.87, -20.11
  # with Eulerian targets (clamp 30), and c = 1.6 .. 2.4 gave -14.78, -14.09, -13.85, -15.07, -17.68 with the
  # semi-Lagrangian targets (clamp 50). c = 1.8: within 0.25 of the best and in the middle of the plateau.
  precision: [[4.5594532639052, 0.0], [0.0, 7.2]]
  # Stabilisation, also chosen by measured average reward (Eulerian, c = 1.6 unless said): the defaults then
  # (clamp 1, curvature 0.2, Jacobian 0.5, no agreement rows) gave -36.8, since the clamp removes positive
  # curvature this value really has;
  # clamp 10 / 30 / 50 / 100 gave -27.4 / -20.6 / -22.5 / -29.3, no clamp diverged (step 36); then curvature
  # 0.05 / 0.08 / 0.1 / 0.12 / 0.15 / 0.4 gave -19584 / -54.4 / -16.27 / -17.17 / -18.66 / -29.2, and Jacobian
  # weight 0.1 / 0.2 / 0.3 / 0.5 / 1.0 gave divergence / -15.70 / -15.92 / -16.27 / -24.99. At c = 1.8 with
  # Jacobian 0.3, semi-Lagrangian targets gave -14.51 (Eulerian -15.39) and clamp 20 / 30 / 50 / 70 / 100 then
  # gave -16.58 / -14.51 / -14.09 / -14.44 / -15.71; curvature 0.05 / 0.15 gave -16.41 / -16.96.
  # clamp_to_domain: true was worse (-17.70 against -16.27, Eulerian, c = 1.6).
  # The default stays Eulerian with clamp 30 (-15.39; -15.05 with the agreement rows below) for the run time:
  # semi-Lagrangian targets solve about 2.5x slower and took the whole run to 59-66 s on the shared 2 cores
  # (target < 60 s). For the better policy:
  #   python train.py --config configs/pendulum.yaml solver.targets=semi_lagrangian solver.hessian_clamp=50
  hessian_clamp: 30.0
  curvature_weight: 0.1
  jacobian_weight: 0.3
  # Neighbour-agreement rows (added later, measured with the settings above): 0 / 0.01 / 0.02 / 0.05 gave
  # -15.39 / -15.34 / -15.05 / -15.78.
  agreement_weight: 0.02
evaluation:
  starts: {low: [-3.141592653589793, -5.0], high: [9.42477796076938, 5.0], grid: [21, 21]}
methods:
  ilqr: {}   # one iLQR per start, zero initial torques; headline: the open-loop controls replayed
