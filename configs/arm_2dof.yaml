# Scenario B of docs/scenarios.md (paper VII-B, Figs. 1, 3, 4): a kinematic planar 2-link arm (l1 = l2 = 1,
# from torchgc/assets/planar_arm_2dof.urdf) among two obstacles, 500 segment centres along the links.
# Results: the README's results table.
name: arm_2dof
seed: 0
# Both cores: the refinement's forward kinematics run on hundreds of thousands of arm states per call and
# parallelise.
threads: 2
problem:
  system: planar_arm
  urdf: planar_arm_2dof.urdf
  end_link: end_effector
  n_points: 500                              # segment centres at s_j = (j - 1/2) (l1 + l2) / 500
  goal: [-1.6, 0.8]                          # x* for the end effector
  goal_weight: [[10.0, 0.0], [0.0, 10.0]]    # Lambda
  control_cost: [[2.0, 0.0], [0.0, 2.0]]     # q
  obstacles:                                 # world coordinates, alpha 1000, Sigma 0.09 I
    - {start: [0.92, 1.31], alpha: 1000.0, covariance: [[0.09, 0.0], [0.0, 0.09]]}
    - {start: [-0.41, 1.55], alpha: 1000.0, covariance: [[0.09, 0.0], [0.0, 0.09]]}
  joint_limits:                              # -50 sum_i [exp(-((th_i + 0.2)/0.15)^2) + exp(-((th_i - pi - 0.2)/0.15)^2)]
    low: [0.0, 0.0]
    high: [3.141592653589793, 3.141592653589793]
    offset: 0.2
    width: 0.15
    weight: 50.0
  horizon: 2.0
  dt: 0.01
solver:
  # the paper's best: 21x21 centres = collocation points on [0, pi]^2 (spacing h = pi/20)
  centres: {low: [0.0, 0.0], high: [3.141592653589793, 3.141592653589793], grid: [21, 21]}
  # S = 8 / h^2 I (h = pi/20): the paper does not give S; chosen by measured average reward over S h^2
  # from 0.5 to 32 with the clamped scheme, before this config moved to the Rusanov scheme (wider kernels blur
  # the obstacles, narrower ones give large controls from the local linear models' steep slopes)
  precision: [[324.2277, 0.0], [0.0, 324.2277]]
  # The Rusanov backward step (docs/scheme.md) with its default options, in place of the clamped
  # scheme's five tuned keys: the arm's flow is slow (q = 2 I), so its dissipation alpha delta / 2 stays
  # small beside the obstacles, and it keeps the kinks the Hessian clamp flattens (docs/history.md has the
  # measured rows).
  method: rusanov
  # Then optimal trajectories from data starts, compared by return, as a trajectory library (docs/method.md 7),
  # planned with the arm's world points thinned to problem.planning_spacing.
  refine: {}
evaluation:
  starts: {low: [0.0, 0.0], high: [3.141592653589793, 3.141592653589793], grid: [15, 15]}
methods:
  # The potential field at the winner of scenario B's full 14 x 9 weight search (w_o = 10^(-6/2) = 1e-3,
  # w_g = 10^(-2/2) = 0.1). The search itself is configs/arm_2dof_potential_field_search.yaml; this config
  # re-evaluates its winner so that the default run stays short.
  potential_field:
    obstacle_weights: {low: -6, high: -6, per_decade: 2, zero: false}
    goal_weights: {low: -2, high: -2, per_decade: 2, zero: false}
    max_rows: 1024                      # trajectories simulated at once (chunks of whole weight pairs)
