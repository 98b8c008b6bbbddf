# Scenario A of docs/scenarios.md (paper VII-A): a kinematic point mass and a sideways U opening towards -x1.
name: point_mass_u
seed: 0
# Both cores: the potential-field search (every weight pair from every start) is most of the run and
# parallelises.
threads: 2
problem:
  system: point_mass
  goal: [8.0, 3.0]
  goal_weight: [[10.0, 0.0], [0.0, 10.0]]   # Lambda
  control_cost: [[1.0, 0.0], [0.0, 1.0]]    # q
  obstacles:                                # 69 bumps 0.25 apart, alpha 150, Sigma 0.5 I
    - {start: [5.5, -0.5], end: [5.5, 6.5], spacing: 0.25, alpha: 150.0, covariance: [[0.5, 0.0], [0.0, 0.5]]}
    - {start: [0.5, -0.5], end: [5.25, -0.5], spacing: 0.25, alpha: 150.0, covariance: [[0.5, 0.0], [0.0, 0.5]]}
    - {start: [0.5, 6.5], end: [5.25, 6.5], spacing: 0.25, alpha: 150.0, covariance: [[0.5, 0.0], [0.0, 0.5]]}
  diffusion: null
  horizon: 5.0
  dt: 0.01
solver:
  centres: {low: [-3.0, -3.0], high: [9.0, 9.0], grid: [13, 13]}   # = collocation points (the paper's)
  precision: [[0.4, 0.0], [0.0, 0.4]]                              # S = I / 2.5
  # Stabilisation: the library defaults (docs/history.md, settings searches).
  # Then optimal trajectories from data starts, compared by return, as a trajectory library (docs/method.md 7).
  refine: {}
evaluation:
  starts: {low: [-3.0, -3.0], high: [9.0, 9.0], grid: [13, 13]}
methods:
  potential_field:                      # u = grad(w_o g + w_g g_T), best pair of a grid search (docs/scenarios.md)
    obstacle_weights: {low: -12, high: 8, per_decade: 4, zero: true}   # {0} U {10^(k/4): k = -12..8}
    goal_weights: {low: -12, high: 4, per_decade: 4, zero: false}      # {10^(k/4): k = -12..4}
    max_rows: 4096                      # trajectories simulated at once (chunks of whole weight pairs)
