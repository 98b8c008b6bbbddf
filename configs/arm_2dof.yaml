# Scenario B of SCENARIOS.md (paper VII-B, Figs. 1, 3, 4): a kinematic planar 2-link arm (l1 = l2 = 1,
# from torchgc/assets/planar_arm_2dof.urdf) among two obstacles, 500 segment centres along the links.
# Measured (this machine, float64, issue 8): GC -10.602; best potential field -10.729 at w_o = 1e-3,
# w_g = 0.1 (the full 14 x 9 search: about 30 CPU-minutes, 84 minutes wall on the shared 2 cores): GC is
# 1.01x better, far from the 1.5x asked (grid-DP optimum -5.41). None of GC's 196 trajectories that start
# clear touches an obstacle (clearance < 1; the potential field's: 32); 29 starts begin inside one.
name: arm_2dof
seed: 0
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
  # S = 8 / h^2 I (h = pi/20): the paper does not give S; chosen by measured average reward over
  # S h^2 in {0.5, 1, 2, 4, 6, 8, 10, 11, 12, 16, 32} (wider kernels blur the obstacles, narrower ones give
  # large controls from the local linear models' steep slopes)
  precision: [[324.2277, 0.0], [0.0, 324.2277]]
  # chosen by measured average reward: the obstacle peaks add dt * (Hessian of g) ~ 165 to the target
  # Hessian each step, so the default clamp at 1 flattens them; at 30 the pass overshoots, at 100 it diverges
  hessian_clamp: 10.0
  jacobian_weight: 0.25
  curvature_weight: 0.2
  # With kernels this narrow neighbouring local models barely overlap and the agreement rows change little
  # (measured over S h^2 in {2, 4, 6}, weights 0.01-0.1: at best equal, -11.28 at 0.01 here); off.
  agreement_weight: 0.0
  # The joint-limit walls (width 0.15) and the obstacles (about 0.2 rad wide in joint space) are no wider
  # than the spacing 0.157, so the points alias them (a limit wall is seen at slope 150 by the edge column,
  # 5 by the next). Filtering g by a Gaussian of std 0.05 in the targets: -10.602 and no touching trajectory,
  # against -11.273 and 2 without; measured at 0.03-0.06 x clamp 7-12: 0.04-0.06 at clamp 10 all keep clear
  # (-10.55 .. -10.60), 0.03 touches (2), 0.08 (5 nodes) grazes (13 at clearance 0.9998).
  reward_smoothing: [0.05]
evaluation:
  starts: {low: [0.0, 0.0], high: [3.141592653589793, 3.141592653589793], grid: [15, 15]}
methods:
  # The potential field at the winner of SCENARIOS B's full 14 x 9 weight search (w_o = 10^(-6/2) = 1e-3,
  # w_g = 10^(-2/2) = 0.1; measured: -10.729). The search itself, about 30 CPU-minutes here, is
  # configs/arm_2dof_potential_field_search.yaml; this config re-evaluates its winner so that the default
  # run stays under a minute.
  potential_field:
    obstacle_weights: {low: -6, high: -6, per_decade: 2, zero: false}
    goal_weights: {low: -2, high: -2, per_decade: 2, zero: false}
    max_rows: 1024                      # rows at once (whole pairs); per row 20% cheaper than 4096 here
