# Scenario B with the potential field's full weight search of SCENARIOS B: w_o in {0} U {10^(k/2): k = -10..2},
# w_g in {10^(k/2): k = -6..2}, every pair from every start. Measured: best w_o = 1e-3, w_g = 0.1, average
# reward -10.729 (the pair configs/arm_2dof.yaml re-evaluates); about 30 CPU-minutes on this 2-core machine.
extends: arm_2dof.yaml
name: arm_2dof_potential_field_search
methods:
  potential_field:
    obstacle_weights: {low: -10, high: 2, per_decade: 2, zero: true}
    goal_weights: {low: -6, high: 2, per_decade: 2, zero: false}
    ray: true                  # 126 pairs in 32 chunks: each chunk a Ray task when Ray is installed
