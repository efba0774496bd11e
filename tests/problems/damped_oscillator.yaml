# The damped oscillator of issue 18: -A is not Hurwitz, so the reverse starts from the exact
# p^f_T (noise: forward); three Diracs. With --set rollout.eps=5e-5 --set rollout.grid=uniform the
# explicit grid diverges in its last step (the rollout stops with exit 4); with the auto grid
# (dense_end) every particle ends on a Dirac.
description: xdot = A x + B u, a damped oscillator with one force input, onto three points.
states: [x, v]
controls: [u]
dynamics:
  A: [[0, 1], [-1, -0.5]]
  B: [[0], [1]]
domain: {unbounded: true}
target:
  mixture:
    - {weight: 0.3, mean: [-2, 0], cov: 0}
    - {weight: 0.4, mean: [0, 1], cov: 0}
    - {weight: 0.3, mean: [2, 0], cov: 0}
noise: forward
horizon: 5.0
dt: 0.01
