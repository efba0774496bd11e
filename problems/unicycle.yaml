# The unicycle of the paper's experiments: steer a cloud of unicycles spread
# uniformly over the arena to a Gaussian at the origin, pointing anywhere.
description: >-
  Unicycle (x, y, heading theta; inputs forward speed v and turn rate omega)
  carried from uniform noise on the arena to N(0, 0.2 I) at the origin, with
  Algorithm 2 (forward SDE through the system, KDE nonholonomic score).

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

noise: {uniform: {}}            # so the reverse starts from fresh uniform draws

horizon: 5.0
dt: 0.05

# 100 snapshots (the defaults for a score law give 4 SDE steps per dt and snapshots dense near
# t = 0, which the 100 keep): the score changes fast there, where the reverse flow must undo
# the sideways spread. The default 8000 forward particles, with score targets at all of them
# and the KDE renormalised at the walls (train.walls: auto). Over seeds 0-4 these settings gave
# covariance errors 0.056, 0.10, 0.16, 0.21, 0.16 and energy ratios 0.0017 to 0.0028; 200
# snapshots and 1500 epochs gave 0.072, 0.13, 0.13 over seeds 0-2, with twice the targets' work
# and 1.5 times the fit's (docs/results.md#issue-19-a-cheaper-unicycle-2026-12-24). The score
# targets' kernel is the default's 0.75 of Scott's bandwidth (train.bandwidth_scale: auto), which
# this file set by hand until 2026-12-24
forward: {snapshots: 100}
train:
  algorithm: score              # Algorithm 2: regress the KDE nonholonomic score
  # 1000 Adam steps on 16384-sample minibatches (lr 3e-3, cosine). On the defaults' worst
  # seed (3), the snapshots, these three keys, extra_queries and bandwidth_scale 0.75 took the
  # covariance error from 0.45 to 0.28 together; none of the four alone below 0.40
  # (measured with 200 snapshots and 1500 epochs, before the score targets' fix of 2026-12-24)
  epochs: 1000
  batch_size: 16384
  lr: 3.0e-3
  # KDE-score targets also at 5000 uniform points per snapshot, not only at the particles:
  # the network then knows the field where lagging particles are (with 1500 epochs instead
  # of 400: covariance error 1.17 -> 0.41)
  extra_queries: 5000
  loss: energy                  # Algorithm 1 only: the energy distance, far better than KDE-KL
  # with `--set train.algorithm=kl`: one backpropagated rollout per epoch (~1 s each), so
  # 400 of them keep the run inside 10 minutes
  kl: {epochs: 400}
report: {plot: [x, y]}
