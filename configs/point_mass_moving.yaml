# Scenario A2 of docs/scenarios.md: no U; a wall at x1 = 3 with a gate (2 < x2 < 4 left open) and one bump moving
# up the wall, centred at (3, -3 + 2.4 t): it passes the gate at about t = 2.5. Everything else as A.
extends: point_mass_u.yaml
name: point_mass_moving
problem:
  obstacles:
    - {start: [3.0, -3.0], end: [3.0, 2.0], spacing: 0.25, alpha: 150.0, covariance: [[0.5, 0.0], [0.0, 0.5]]}
    - {start: [3.0, 4.0], end: [3.0, 9.0], spacing: 0.25, alpha: 150.0, covariance: [[0.5, 0.0], [0.0, 0.5]]}
    - {start: [3.0, -3.0], alpha: 150.0, covariance: [[0.5, 0.0], [0.0, 0.5]], velocity: [0.0, 2.4]}
solver:
  clamp_to_domain: true   # a start on the wall at the domain's corner leaves the box; see docs/CONFIG.md
  # Scenario A's stabilisation (the defaults) diverges here: the wall lies on the collocation column x1 = 3,
  # where v has a kink; the best of a measured grid of stabilisers (README, "Where gradient collocation loses").
  curvature_weight: 0.1
  hessian_clamp: 1.0
methods:
  potential_field: {}     # the weight grids of point_mass_u.yaml; g at the bumps' positions at each time
  frozen_obstacles: {}
