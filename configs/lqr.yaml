# A coupled 2-D linear-quadratic problem: gradient collocation must reproduce the Riccati recursion exactly.
name: lqr
seed: 0
problem:
  system: linear
  A: [[0.0, 1.0], [-1.0, -0.3]]   # a damped oscillator: coupled
  B: [[0.0], [1.0]]               # rank 1: only the velocity is actuated
  Q: [[1.0, 0.0], [0.0, 0.5]]     # state reward -1/2 x'Qx
  R: [[0.5]]                      # control cost q
  Qf: [[4.0, 1.0], [1.0, 2.0]]    # terminal reward -1/2 x'Qf x
  C: null                         # no noise
  horizon: 2.0
  dt: 0.01
  discount: null
solver:
  centres: {low: [-2.0, -2.0], high: [2.0, 2.0], grid: [9, 9]}
  precision: [[4.0, 0.0], [0.0, 4.0]]   # kernel width comparable to the 0.5 spacing
evaluation:
  starts: {low: [-1.5, -1.5], high: [1.5, 1.5], grid: [7, 7]}
methods:
  riccati: {}
