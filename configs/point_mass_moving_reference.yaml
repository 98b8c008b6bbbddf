# Scenario A2 (point_mass_moving.yaml) with the grid-DP reference: the optimum on the moving problem, and the
# optimum of the problem with the bump frozen at its start evaluated on the moving one (what an optimal policy
# that ignores the motion costs, and whether it touches the bump). Two DP solves of 121 x 121 nodes.
extends: point_mass_moving.yaml
name: point_mass_moving_reference
methods:
  frozen_grid_dp: {method: frozen_obstacles, solver: grid_dp}
  grid_dp: {}             # last: it reports every earlier method's gap to it
