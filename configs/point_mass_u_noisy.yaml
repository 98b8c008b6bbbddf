# Scenario A-noisy of SCENARIOS.md: scenario A with c = 0.5 I; the solver accounts for the noise (trace term)
# and the evaluation averages 64 seeded Euler-Maruyama draws per start.
extends: point_mass_u.yaml
name: point_mass_u_noisy
problem:
  diffusion: [[0.5, 0.0], [0.0, 0.5]]
evaluation:
  samples: 64
  seed: 0
