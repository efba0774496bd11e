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

# Placeholder settings, to be tuned.
forward: {particles: 2000, snapshots: 50}
train:
  algorithm: kl                 # Algorithm 1
  loss: energy                  # energy distance between clouds instead of the KDE-KL
rollout: {particles: 2000}
report: {plot: [x1, x2]}
