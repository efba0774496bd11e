# A Dirac-mixture target on a non-Hurwitz LTI system, with no stage options: the defaults
# choose the closed-form law (train.algorithm auto -> gramian), the stop before T and the
# grid refined towards it (rollout.eps, rollout.grid auto: `diffplan status` shows why).
description: >-
  An oscillator whose own motion grows (A has eigenvalues 0.1 +- i), driven by one force
  input, steered from the forward law at T onto three points with weights 0.3, 0.4, 0.3.

states: [p, q]
controls: [u]

dynamics:
  A: [[0.1, 1], [-1, 0.1]]
  B: [[0], [1]]

domain: {unbounded: true}

target:
  mixture:
    - {weight: 0.3, mean: [-2, 0], cov: 0}     # cov 0: a Dirac
    - {weight: 0.4, mean: [0, 1], cov: 0}
    - {weight: 0.3, mean: [2, 0], cov: 0}

horizon: 4.0
dt: 0.01
