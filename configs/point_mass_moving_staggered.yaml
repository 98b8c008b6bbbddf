# Scenario A2 with one deliberate change: the collocation points are the 12x12 cell midpoints of the paper's
# 13x13 centres. In A2 the wall lies on the centre column x1 = 3, and collocation points on an obstacle's
# ridge draw every trajectory to the gate (README, "Where gradient collocation loses").
extends: point_mass_moving.yaml
name: point_mass_moving_staggered
solver:
  collocation_points: {low: [-2.5, -2.5], high: [8.5, 8.5], grid: [12, 12]}
  # Chosen by measured average reward over a grid of agreement, curvature, clamp and Jacobian weights; the
  # good settings lie along a ridge with the curvature weight about half the Jacobian weight.
  agreement_weight: 0.05
  curvature_weight: 0.25
  hessian_clamp: 3.0
