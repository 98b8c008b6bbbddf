# Scenario C (pendulum.yaml) with the grid-DP reference. Its grid is the start box padded by 0.4 pi in theta
# and widened to |thetadot| <= 9: the start grid padded by 10 % reaches |thetadot| = 6 only, which the
# swing-ups exceed, so a share of their states left it and saw V held at its boundary value. The run
# reports that share (states outside the grid).
extends: pendulum.yaml
name: pendulum_reference
methods:
  grid_dp:                # last: it reports every earlier method's gap to it
    low: [-4.398229715025710, -9.0]
    high: [10.681415022205297, 9.0]
