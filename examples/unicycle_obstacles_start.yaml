# The obstacle unicycle with a start: the swarm parked left of the two discs, steered
# through the gap to the Gaussian at the origin (the first leg spreads it to uniform noise
# on the free arena, the second is problems/unicycle_obstacles.yaml's law, with the KDE
# renormalised at the walls for both legs).
#   diffplan run examples/unicycle_obstacles_start.yaml
description: >-
  Unicycle from a blob at (-2.2, 0), left of two discs at (0, 1.8) and (0, -1.8)
  with radius 0.6, to N(0, 0.2 I) at the origin between them: p_start -> uniform
  noise on the free arena -> p_target.
  Forward and reverse particles are mirrored at the discs and the box.

states: [x, y, theta]
controls: [v, omega]

dynamics:
  inputs:
    v: [cos(theta), sin(theta), 0]
    omega: [0, 0, 1]

domain:
  box: {x: [-3, 3], y: [-3, 3], theta: [-pi, pi]}
  periodic: [theta]

# Discs in the (x, y) plane; theta is free inside them (cylinders in R^3).
obstacles:
  - {ball: {center: {x: 0, y: 1.8}, radius: 0.6}}
  - {ball: {center: {x: 0, y: -1.8}, radius: 0.6}}

target:
  gaussian: {mean: [0, 0, 0], cov: 0.2}

# 2.2 left of the target's mean, out of the discs' way
start:
  gaussian: {mean: [-2.2, 0, 0], cov: [0.1, 0.1, 0.2]}
  horizon: 12.0

noise: {uniform: {}}            # uniform on the box minus the discs

horizon: 10.0
dt: 0.05

# The defaults for a score law: 50 snapshots, dense near t = 0 where the marginals change
# fastest, 4 SDE steps per dt:
# energy ratio (x, y) 0.0148 and cov error 0.94 against 0.0214 and 1.08 with 50 uniform
# snapshots at 1 substep (0.0212 with 100 dense ones). 20000 particles rather than 5000, with
# the narrower KDE below: energy ratio (x, y) 0.0148 -> 0.0070, cov error (x, y) 0.94 -> 0.50
# (train.seed 1: 0.0140 -> 0.0049, 0.90 -> 0.53)
forward: {particles: 20000}
train:
  algorithm: score
  # 1500 Adam steps on 16384-sample minibatches (lr 3e-3, cosine); train, KDE targets of the
  # 20000 particles included, takes about 4 min
  epochs: 1500
  batch_size: 16384
  lr: 3.0e-3
  # KDE-score targets also at 5000 uniform points of the free set per snapshot: the network
  # then knows the field behind the discs, where particles otherwise stall
  # (energy ratio (x, y) 0.10 -> 0.05 at 300 epochs)
  extra_queries: 5000
  # the KDE bandwidth of the score targets times 0.6: less smoothing bias (with 20000
  # particles, 0.7 gave energy ratio (x, y) 0.0111 and cov error 0.70; 0.4 with 5000 particles
  # gave 0.0243, and 0.25% of the particles put back from a disc)
  bandwidth_scale: 0.6
  # train.walls stays auto (the KDE renormalised at the walls), unlike the shipped file's
  # `none`: the first leg's law, run backwards, pushes particles into the walls where the KDE
  # misses the kernels' mass beyond them (docs/results.md#from-where-the-swarm-is-start-distributions)
  loss: energy                  # Algorithm 1 only: the energy distance, far better than KDE-KL
  # with `--set train.algorithm=kl`: Algorithm 1 starts from the score network above (fitted
  # first, with the options outside this block), then 120 backpropagated 200-step rollouts
  # (~1.9 s each) at a 30x smaller learning rate: energy ratio (x, y) 0.0027, cov error (x, y)
  # 0.11 with the rollout's handover below (0.0046 and 0.65 without it), 421 s. From random
  # weights, 300 epochs at lr 3e-3 (what fits in 10 minutes) reached 0.021 and 0.86 (0.038 and
  # 1.93 without the handover)
  kl: {init: score, epochs: 120, lr: 1.0e-4}
# The rollout: 400 rk4 steps (`auto` gives them with the handover at obstacles since 2026-12-25; set
# here for the first leg, which runs without the handover and would take horizon / dt), not horizon / dt = 200: with 200, 0.05% to 0.10% of the particles had to be
# put back from a disc (one, held on a disc's outer cap, crossed it in the last step, where the
# field is strongest); with 400, and the obstacle guard's rate doubled with them, none.
# The handover, rollout.handover 0.1: where the forward density at T - t is below 0.1 times the
# uniform p_n (behind the discs, far from the target late in the rollout) the law blends into the KDE field at kernel
# 0.35, a network's weak spot: the 74 of 2000 particles the network left more than 1.5 from the
# origin come home, and the covariance error (x, y) goes from 0.50 to 0.13 with `score`
# (energy ratio 0.0070 -> 0.0058), from 0.65 to 0.11 with `kl`; one particle of 2000 put back
# from a disc in each (none without it; 2 of 2000 with rollout.seed 2). The rollout took
# 278 s instead of 24 s on a 2-core VM (110 s since its screen adds the kernels in tiers,
# 2026-12-23). The README has the variants (level, kernel, seeds)
# The first leg runs without the handover, its inputs held to its law's own on the start's
# forward clouds (docs/theory.md#start-distributions): with the handover 5.35% of the
# particles were put back from a disc on it, now none (docs/results.md)
rollout: {steps: 400}
report: {plot: [x, y]}
