# The 4-D cart-pole swing-up (issue 16): a force on a frictionless cart carrying a pole with a tip mass
# (Tedrake, Underactuated Robotics, ch. 3). State (x, theta, xdot, thetadot), theta = 0 upright, +-pi hanging
# down, positive theta tilts the tip towards +x. GC against batched iLQR and MPPI, same rollout and metric.
name: cartpole
seed: 0
problem:
  system: cartpole
  cart_mass: 1.0        # m_c
  pole_mass: 0.1        # m_p, at the tip
  length: 0.5           # l
  gravity: 9.81         # g
  control_cost: 0.1     # q: cost 1/2 q f^2
  # The track |x| <= 2.4 as a smooth wall: -wall_weight [exp(-((x + 2.5)/0.2)^2) + exp(-((x - 2.5)/0.2)^2)]
  # per second (bumps centred wall_offset outside the track), negligible inside |x| < 1.9.
  track: 2.4
  wall_offset: 0.1
  wall_width: 0.2
  wall_weight: 100.0
  # Terminal reward for upright and still at x = 0, periodic in theta (smooth enough to collocate):
  #   -position_weight x^2 - 2 angle_weight (1 - cos theta) - velocity_weight xdot^2 - angular_velocity_weight thetadot^2
  # Hanging still costs 4 angle_weight = 40, far more than a swing-up's force: with q = 0.1 the optimum swings
  # up, and with forces of a few newtons it must pump (the pole swings back and forth below the horizontal
  # before it rises; benchmarks/cartpole_swing_up.py counts the swings of iLQR's trajectories).
  position_weight: 1.0
  angle_weight: 10.0
  velocity_weight: 1.0
  angular_velocity_weight: 1.0
  horizon: 3.0
  dt: 0.01
  discount: null
solver:
  # 9^4 centres = collocation points on a box that contains the baselines' trajectories from every start:
  # x in [-2, 2], theta in [-2 pi, 2 pi] (a start at theta = pi may swing up to 0 or to 2 pi), xdot in
  # [-3, 3], thetadot in [-10, 10]. Spacings h = (0.5, pi/2, 0.75, 2.5).
  # 9^4 = 6561 centres, K = 32,805 weights: the sparse path (a truncated basis, its normal matrix factored
  # once by a sparse Cholesky; linear_solver auto). Its cost is set by the truncation radius in spacings,
  # sqrt(-ln tol / c) for S = c diag(1 / h^2): at c = 1 the factor is nearly dense, so the kernels are
  # narrower than the spacing, S = 3 diag(1 / h^2), and dropped beyond 1.24 spacings (tol 1e-2).
  centres: {low: [-2.0, -6.283185307179586, -3.0, -10.0], high: [2.0, 6.283185307179586, 3.0, 10.0], grid: [9, 9, 9, 9]}
  precision:
    - [12.0, 0.0, 0.0, 0.0]
    - [0.0, 1.2158542037080533, 0.0, 0.0]
    - [0.0, 0.0, 5.333333333333333, 0.0]
    - [0.0, 0.0, 0.0, 0.48]
  truncation: 0.01
  # Stabilisers: the library defaults. With q = 0.1 the closed loop is stiff (M = b q^-1 b' is large), so the
  # pass sub-steps where dt max rho(J_f) exceeds solver.cfl (README, the cart-pole paragraph).
  # That pass diverges on this problem (docs/history.md), so it is skipped: the refinement runs alone, from zero
  # controls, over the collocation box. Set backward_pass: true to try it.
  backward_pass: false
  refine:
    # Data starts: a cell-centred 4 x 17 x 3 x 3 grid over the box (spacings 1, 4 pi/17, 2, 6.7). The odd
    # counts put starts upright and at rest (theta = 0): iLQR balances from there, and the exchange
    # carries the balancing family to the tilted starts, where iLQR from zero controls lets the pole spin
    # through full turns, trajectories a library cannot track from a neighbouring state.
    data_grid: [4, 17, 3, 3]
evaluation:
  # 9 x 4 starts at rest: theta in [-pi, pi] (9 values, pi/4 apart) and x in {-1, -1/3, 1/3, 1}. The x grid has
  # an even count on purpose: at (x, theta) = (0, +-pi) the problem is mirror-symmetric, the optimal force is
  # two-valued (swing either way), and a deterministic method started from zero controls or a symmetric fit
  # stays at that saddle; the grid measures swing-ups, not tie-breaking.
  starts: {low: [-1.0, -3.141592653589793, 0.0, 0.0], high: [1.0, 3.141592653589793, 0.0, 0.0], grid: [4, 9, 1, 1]}
methods:
  ilqr: {}   # one iLQR per start, zero initial forces; headline: the open-loop forces replayed
  # A receding-horizon MPPI over every start in one batch, each update planning to the horizon; samples and
  # temperature (which also sets the control noise) chosen by the measured search of
  # a measured search (docs/history.md, settings searches).
  mppi: {samples: 1024, temperature: 0.0003}
