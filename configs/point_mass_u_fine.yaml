# Scenario A on a finer grid: 31 x 31 centres (= collocation points) at the same S h^2 as point_mass_u.yaml
# (S = I / 2.5 at spacing 1; here spacing 0.4, S = 2.5 I). Everything else is the base config's.
extends: point_mass_u.yaml
name: point_mass_u_fine
solver:
  centres: {low: [-3.0, -3.0], high: [9.0, 9.0], grid: [31, 31]}
  precision: [[2.5, 0.0], [0.0, 2.5]]
