# Scenario A2 with one deliberate change: the collocation points are the 12x12 cell midpoints of the paper's
# 13x13 centres. In A2 the wall lies on the centre column x1 = 3, and collocation points on an obstacle's
# ridge draw every trajectory to the gate (configs/point_mass_moving.yaml, measured: average reward -280.7,
# 0 of 169 starts reach the goal); off the ridge all 169 reach it (-82.0).
extends: point_mass_moving.yaml
name: point_mass_moving_staggered
solver:
  collocation_points: {low: [-2.5, -2.5], high: [8.5, 8.5], grid: [12, 12]}
