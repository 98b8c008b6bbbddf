"""The experiment layer: configs, methods, figures, tensorboard and the run directory (used by train.py).

The core (problem, basis, solver, policy, rollout) never imports this package.
"""
