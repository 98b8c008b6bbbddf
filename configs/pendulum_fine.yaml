# Scenario C on a finer grid: 29 x 29 centres (= collocation points) at the same S h^2 as pendulum.yaml
# (S = 1.8 diag(1 / h_theta^2, 1 / h_thetadot^2) with h = (4 pi / 28, 10 / 28)). Everything else is the base's.
extends: pendulum.yaml
name: pendulum_fine
solver:
  centres: {low: [-3.141592653589793, -5.0], high: [9.42477796076938, 5.0], grid: [29, 29]}
  precision: [[8.936528397254195, 0.0], [0.0, 14.112]]
