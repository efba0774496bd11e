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

# No stage option but the algorithm: the defaults for a law fitted to KDE scores (8000 forward
# particles, 4 SDE steps per dt, 50 snapshots dense near t = 0, score targets at every particle
# and at 2000 uniform points per snapshot, the kernel 0.75 of Scott's bandwidth, the KDE
# renormalised at the walls, 2000 Adam steps on 4096-sample minibatches; `diffplan status`
# shows each with its reason). Until 2026-12-24 this file set 100 snapshots, 1000 epochs on
# 16384-sample minibatches at lr 3e-3 and 5000 extra queries; over seeds 0-4 the defaults end
# as docs/results.md#the-shipped-files-with-no-tuning-keys-2026-12-24 says.
train:
  algorithm: score              # Algorithm 2: regress the KDE nonholonomic score (what auto picks)
report: {plot: [x, y]}
