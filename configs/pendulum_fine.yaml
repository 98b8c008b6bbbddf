# Scenario C on a finer grid: 33 x 33 centres (= collocation points) at the same S h^2 as pendulum.yaml
# (S = 1.8 diag(1 / h_theta^2, 1 / h_thetadot^2) with h = (4 pi / 32, 10 / 32)): the finest rung of
# benchmarks/convergence.py whose solve stays within issue 14's minute (benchmarks/results/convergence.md).
# Everything else is the base's.
extends: pendulum.yaml
name: pendulum_fine
solver:
  centres: {low: [-3.141592653589793, -5.0], high: [9.42477796076938, 5.0], grid: [33, 33]}
  precision: [[11.672200355597312, 0.0], [0.0, 18.432]]
