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

# 200 snapshots (the defaults for a score law give 4 SDE steps per dt and snapshots dense near
# t = 0, which the 200 keep): the score changes fast there, where
# the reverse flow must undo the sideways spread (uniform snapshots: covariance error
# 0.41 -> 0.29 with the substeps; dense_start: mean error 0.045 -> 0.023, and 0.066 -> 0.042
# with train.seed 1). 40000 particles rather than 5000, with the narrower KDE and the targets
# at 10000 of them below: energy ratio 0.0067 -> 0.0023, covariance error 0.34 -> 0.19, mean
# error 0.023 -> 0.029 (train.seed 1: 0.0076 -> 0.0034, 0.35 -> 0.19, 0.042 -> 0.012)
forward: {particles: 40000, snapshots: 200}
train:
  algorithm: score              # Algorithm 2: regress the KDE nonholonomic score
  # 1500 Adam steps on 16384-sample minibatches (lr 3e-3, cosine); train, KDE targets
  # included, takes about 8 min
  epochs: 1500
  batch_size: 16384
  lr: 3.0e-3
  # KDE-score targets also at 5000 uniform points per snapshot, not only at the particles:
  # the network then knows the field where lagging particles are (with 1500 epochs instead
  # of 400: covariance error 1.17 -> 0.41)
  extra_queries: 5000
  # the score targets at the first 10000 particles of each snapshot, but of the KDE of all
  # 40000: a finer density estimate for the cost of 4 x 10000 particles' targets, not 16 x
  # (with 10000 particles, targets at all of them: covariance error 0.34, 0.21 with seed 1)
  fit_particles: 10000
  # the KDE bandwidth of the score targets times 0.75: less smoothing bias, and with many
  # particles not too noisy (0.6 with 10000 particles: mean error 0.077 with train.seed 1)
  bandwidth_scale: 0.75
  # the KDE of the score targets as it was before the default renormalised it at the walls
  # (train.walls: auto); the results in the README were measured so (docs/results.md has
  # this problem with the default too)
  walls: none
  loss: energy                  # Algorithm 1 only: the energy distance, far better than KDE-KL
  # with `--set train.algorithm=kl`: one backpropagated rollout per epoch (~1 s each), so
  # 400 of them keep the run inside 10 minutes
  kl: {epochs: 400}
report: {plot: [x, y]}
