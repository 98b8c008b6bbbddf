# The resolution ladder of paper Fig. 3 on scenario B: configs/arm_2dof.yaml, with GC also solved and
# evaluated at n x n centres = collocation points for every n below. S scales with (n - 1)^2
# (solver.resolutions_scale_precision), so the kernels exp(-8 |x - mu|^2 / h^2) keep their shape against the
# grid spacing h at every n.
extends: arm_2dof.yaml
name: arm_2dof_resolutions
solver:
  resolutions: [5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25]
