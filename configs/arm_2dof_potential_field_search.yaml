# Scenario B with the potential field's full weight search: w_o in {0} U {10^(k/2): k = -10..2},
# w_g in {10^(k/2): k = -6..2}, every pair from every start; configs/arm_2dof.yaml re-evaluates its winner.
extends: arm_2dof.yaml
name: arm_2dof_potential_field_search
methods:
  potential_field:
    obstacle_weights: {low: -10, high: 2, per_decade: 2, zero: true}
    goal_weights: {low: -6, high: 2, per_decade: 2, zero: false}
    ray: true                  # 126 pairs in 32 chunks: each chunk a Ray task when Ray is installed
