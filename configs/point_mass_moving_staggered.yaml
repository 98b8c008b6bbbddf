# Scenario A2 with one deliberate change: the collocation points are the 12x12 cell midpoints of the paper's
# 13x13 centres. In A2 the wall lies on the centre column x1 = 3, and collocation points on an obstacle's
# ridge draw every trajectory to the gate (configs/point_mass_moving.yaml, measured: average reward -147.6 with
# its best stabilisation, -280.9 without agreement rows).
extends: point_mass_moving.yaml
name: point_mass_moving_staggered
solver:
  collocation_points: {low: [-2.5, -2.5], high: [8.5, 8.5], grid: [12, 12]}
  # Chosen by measured average reward over 108 combinations of agreement (0.03-0.07), curvature (0.15-0.3),
  # clamp (3-7) and Jacobian weight (0.4-0.6): -30.3 here; along the same ridge (curvature about half the
  # Jacobian weight) -28.1 to -33.7, off it often much worse or diverged (curvature 0.3 here: -362).
  # Without agreement rows (curvature 0.2, clamp 1): -82.0.
  agreement_weight: 0.05
  curvature_weight: 0.25
  hessian_clamp: 3.0
  jacobian_weight: 0.5
