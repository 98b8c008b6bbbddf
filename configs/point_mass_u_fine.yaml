# Scenario A on a finer grid: 37 x 37 centres (= collocation points) at the same S h^2 as point_mass_u.yaml
# (S = I / 2.5 at spacing 1; here spacing 1/3, S = 3.6 I): the finest rung of benchmarks/convergence.py whose
# solve stays within issue 14's minute (benchmarks/results/convergence.md). Everything else is the base's.
extends: point_mass_u.yaml
name: point_mass_u_fine
solver:
  centres: {low: [-3.0, -3.0], high: [9.0, 9.0], grid: [37, 37]}
  precision: [[3.6, 0.0], [0.0, 3.6]]
