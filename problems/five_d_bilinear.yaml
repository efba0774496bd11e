# The paper's 5-D bilinear system: two inputs, and x3, x4, x5 are reached only
# through Lie brackets of g1 with g2 and then with g1 again (depth 4).
description: >-
  Five-dimensional bilinear driftless system x1' = u1, x2' = u2, x3' = x2 u1,
  x4' = x3 u1, x5' = x4 u1 on (-4, 4)^5, from uniform noise to N(0, 0.5 I),
  horizon 6, trained with Algorithm 1 (backpropagation through the rollout).
  The Ito correction of its Stratonovich forward noise is (0, 0, 0, x2, x3).

states: [x1, x2, x3, x4, x5]
controls: [u1, u2]

# Written as on paper; diffplan checks it is affine in (u1, u2) and splits it
# into g1 = (1, 0, x2, x3, x4), g2 = (0, 1, 0, 0, 0).
dynamics:
  xdot: [u1, u2, x2*u1, x3*u1, x4*u1]

domain:
  box: {x1: [-4, 4], x2: [-4, 4], x3: [-4, 4], x4: [-4, 4], x5: [-4, 4]}

target:
  gaussian: {mean: [0, 0, 0, 0, 0], cov: 0.5}

noise: {uniform: {}}

horizon: 6.0
dt: 0.05

# Tuned for a full `diffplan run` in ~3 min on a shared 2-core CPU (measured energy_ratio
# 0.030 against the target 0.05; training 600 epochs at ~0.25 s); 1200 epochs since 2026-12-25: over
# seeds 0-4 the covariance error 0.41 to 0.93 (median 0.62) against 0.92 to 1.17 at 600, energy ratio
# 0.019 to 0.060 against 0.032 to 0.42, 254 s for seed 0 on one thread beside another run; 2400
# epochs gave 0.36 on seed 0 in 11 min (docs/results.md#the-5-d-system-with-more-epochs-2026-12-25).
# The covariance misses issue 18's 0.3 either way. Only the terminal cloud is in the loss (loss_snapshots: 1):
# the isotropic forward marginals p^f_{T-t} are not paths this nonholonomic system can follow,
# and tracking them costs terminal accuracy. dt: 0.05 matters: the training rollout is
# explicit Euler at dt, and at dt = 0.1 the network learns to exploit the Euler steps (energy
# ratio 0.022 with Euler, 0.047 on the converged ODE); at 0.05 the RK4 rollout agrees.
train:
  algorithm: kl                 # Algorithm 1
  loss: energy                  # energy distance between clouds instead of the KDE-KL
  loss_snapshots: 1
  particles: 800
  epochs: 1200
  lr: 2.0e-3
  hidden: [128, 128]
report: {plot: [x1, x2]}
