# Scenario B on a finer grid: 31 x 31 centres (= collocation points) on [0, pi]^2 at the same S h^2 = 8 as
# arm_2dof.yaml (h = pi / 30). Everything else is the base config's.
extends: arm_2dof.yaml
name: arm_2dof_fine
solver:
  centres: {low: [0.0, 0.0], high: [3.141592653589793, 3.141592653589793], grid: [31, 31]}
  precision: [[729.512325, 0.0], [0.0, 729.512325]]
