# The paper's 4-D LTI example, with its displayed matrices (method.md: these
# disagree with its equation list; -A has eigenvalues {0, -1, 0, -1}, so there
# is no stationary law and the reverse starts from the exact p^f_T).
description: >-
  Linear system xdot = A x + B u with the paper's displayed (A, B), from the
  forward law at T to an even mixture of Diracs at (-5, 0, 5, 0) and
  (5, 0, -5, 0); closed-form Gramian feedback, RK4 on a grid dense near T,
  stopping eps before T where the Dirac score blows up.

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

# No stage option but the algorithm. RK4 (the default) on the grid `auto` chooses for a Dirac
# target, dense_end (half the steps uniform in t, half uniform in log(T - t)), stopping
# eps = 7.8e-5 before T (auto: the forward spread about each Dirac a quarter of
# rollout.dirac_radius; `diffplan status` shows why). The file set eps 5e-5 until 2026-12-24;
# over seeds 0-4 auto's eps leaves 99.85% or more within 0.05 of a Dirac
# (docs/results.md#the-shipped-files-with-no-tuning-keys-2026-12-24).
train:
  algorithm: gramian            # closed form, no network
report: {plot: [x1, x3]}
