# The paper's 4-D LTI example, with its displayed matrices (method.md: these
# disagree with its equation list; -A has eigenvalues {0, -1, 0, -1}, so there
# is no stationary law and the reverse starts from the exact p^f_T).
description: >-
  Linear system xdot = A x + B u with the paper's displayed (A, B), from the
  forward law at T to an even mixture of Diracs at (-5, 0, 5, 0) and
  (5, 0, -5, 0); closed-form Gramian feedback, RK4 on a grid dense near T,
  stopping eps = 5e-5 before T where the Dirac score blows up.

states: [x1, x2, x3, x4]
controls: [u1, u2]

dynamics:
  A: [[0, 1, 0, 0],
      [0, 1, 0, 0],
      [0, 0, 0, 1],
      [0, 0, 0, 1]]
  B: [[0, 0],
      [1, 0],
      [0, 0],
      [0, 1]]

domain: {unbounded: true}

target:
  mixture:
    - {weight: 0.5, mean: [-5, 0, 5, 0], cov: 0}    # cov 0: a Dirac
    - {weight: 0.5, mean: [5, 0, -5, 0], cov: 0}

noise: forward                  # no stationary noise law exists: start from p^f_T

horizon: 5.0
dt: 0.01

train:
  algorithm: gramian            # closed form, no network
rollout:
  # RK4 (the default) on the grid `auto` chooses for eps > 0: dense_end, half the steps
  # uniform in t, half uniform in log(T - t)
  # The exact law at T - eps has velocity spread sqrt(2 eps) around each Dirac: eps = 1e-3
  # puts only ~47% within 0.05; at 5e-5 (sigma 0.01) the 99th percentile is ~0.03.
  eps: 5.0e-5
report: {plot: [x1, x3]}
