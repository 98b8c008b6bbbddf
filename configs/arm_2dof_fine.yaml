# Scenario B on a finer grid: 25 x 25 centres (= collocation points) on [0, pi]^2 at the same S h^2 = 8 as
# arm_2dof.yaml (h = pi / 24): issue 14's finest resolution, chosen by the solve times in
# benchmarks/results/convergence.md. Everything else is the base config's.
extends: arm_2dof.yaml
name: arm_2dof_fine
solver:
  centres: {low: [0.0, 0.0], high: [3.141592653589793, 3.141592653589793], grid: [25, 25]}
  precision: [[466.888014, 0.0], [0.0, 466.888014]]
