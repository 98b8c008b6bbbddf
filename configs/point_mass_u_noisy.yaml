# Scenario A-noisy of docs/scenarios.md: scenario A with c = 0.5 I; the solver accounts for the noise (trace term)
# and the evaluation averages 64 seeded Euler-Maruyama draws per start.
extends: point_mass_u.yaml
name: point_mass_u_noisy
problem:
  diffusion: [[0.5, 0.0], [0.0, 0.5]]
evaluation:
  samples: 64
  seed: 0
methods:
  potential_field:        # the weight grids of point_mass_u.yaml
    search_samples: 4     # draws per start in the search; the winner is reported with evaluation.samples
