# The shipped unicycle with a start: a swarm parked in one corner of the arena, headings
# around east, steered to the Gaussian at the origin. The first leg spreads the corner
# blob to uniform noise (the start law run backwards), the second is problems/unicycle.yaml's
# own law (same keys, so its trained law is shared). With the shipped unicycle's settings
# both laws train (docs/results.md#from-where-the-swarm-is-start-distributions).
#   diffplan run examples/unicycle_start.yaml
description: >-
  Unicycle carried from a blob in the corner (-2, -2) to N(0, 0.2 I) at the origin:
  p_start -> uniform noise -> p_target, each leg an Algorithm 2 law.

states: [x, y, theta]
controls: [v, omega]

# Driftless: xdot = v (cos theta, sin theta, 0) + omega (0, 0, 1).
# [g_v, g_omega] = (sin theta, -cos theta, 0): controllable at bracket depth 2.
dynamics:
  inputs:
    v: [cos(theta), sin(theta), 0]
    omega: [0, 0, 1]

domain:
  box: {x: [-3, 3], y: [-3, 3], theta: [-pi, pi]}
  periodic: [theta]             # the heading wraps around

target:
  gaussian: {mean: [0, 0, 0], cov: 0.2}

# 2.8 from the target's mean; the first leg's horizon is longer than the problem's: from
# a corner the forward law needs longer to spread over the arena (the start's forward
# stage measures it, docs/theory.md#does-the-forward-law-reach-p_n)
start:
  gaussian: {mean: [-2, -2, 0], cov: [0.1, 0.1, 0.2]}
  horizon: 12.0

noise: {uniform: {}}            # so the reverse starts from fresh uniform draws

horizon: 5.0
dt: 0.05

# 200 snapshots (the defaults for a score law give 4 SDE steps per dt and snapshots dense near
# t = 0, which the 200 keep): the score changes fast there, where the reverse flow must undo
# the sideways spread. The default 8000 forward particles, with score targets at all of them
# and the KDE renormalised at the walls (train.walls: auto): over seeds 0-4 these settings gave
# covariance errors 0.17, 0.14, 0.18, 0.28, 0.15, where 40000 particles with targets at 10000
# of them gave 0.20, 0.10, 0.27, 0.18, 0.22 in 2.8 times the time (docs/results.md).
forward: {snapshots: 200}
train:
  algorithm: score              # Algorithm 2: regress the KDE nonholonomic score
  # 1500 Adam steps on 16384-sample minibatches (lr 3e-3, cosine). On the defaults' worst
  # seed (3), the 200 snapshots, these three keys, extra_queries and bandwidth_scale took the
  # covariance error from 0.45 to 0.28 together; none of the four alone below 0.40
  epochs: 1500
  batch_size: 16384
  lr: 3.0e-3
  # KDE-score targets also at 5000 uniform points per snapshot, not only at the particles:
  # the network then knows the field where lagging particles are (with 1500 epochs instead
  # of 400: covariance error 1.17 -> 0.41)
  extra_queries: 5000
  # the KDE bandwidth of the score targets times 0.75: less smoothing bias
  bandwidth_scale: 0.75
  loss: energy                  # Algorithm 1 only: the energy distance, far better than KDE-KL
  # with `--set train.algorithm=kl`: one backpropagated rollout per epoch (~1 s each), so
  # 400 of them keep the run inside 10 minutes
  kl: {epochs: 400}
report: {plot: [x, y]}
