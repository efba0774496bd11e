# The paper's unicycle among obstacles: the particles must reach the origin
# through the gap between two discs on the y axis.
description: >-
  Unicycle from uniform noise on the arena minus two discs, at (0, 1.8) and
  (0, -1.8) with radius 0.6, to N(0, 0.2 I) at the origin; horizon 10.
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

noise: {uniform: {}}            # uniform on the box minus the discs

horizon: 10.0
dt: 0.05

# The defaults for a score law: 50 snapshots, dense near t = 0 where the marginals change
# fastest, 4 SDE steps per dt, and 8000 forward particles. 8000 particles and 1000 epochs, over
# seeds 0-4: energy ratio (x, y) 0.0086 to 0.0118, cov error (x, y) 0.10 to 0.16, none inside,
# 0 to 0.2% put back from a disc (median 0.05%), 77 s on a 2-core VM; 20000 particles and 1500
# epochs gave 0.0019 and 0.069 (one seed, 966 s while other benchmarks shared the cores);
# 12000 particles, 0.0032 to 0.0058 and 0.063 to 0.17, 0 to 0.15% put back
# (docs/results.md#issue-19-a-cheaper-obstacle-unicycle-2026-12-24). Since the steps that enter a
# disc are retaken in substeps (2026-12-25), seeds 0-4: energy ratio 0.0049 to 0.0062, cov error
# 0.14 to 0.22 ((x, y) 0.10 to 0.17), none put back. The train keys below stay: at the defaults'
# the median cov error was 34% worse (only epochs, batch, lr and extra queries: the energy ratio
# 26% worse; docs/results.md#steps-retaken-round-an-obstacle-2026-12-25)
train:
  algorithm: score
  # 1000 Adam steps on 16384-sample minibatches (lr 3e-3, cosine)
  epochs: 1000
  batch_size: 16384
  lr: 3.0e-3
  # KDE-score targets also at 5000 uniform points of the free set per snapshot: the network
  # then knows the field behind the discs, where particles otherwise stall
  # (energy ratio (x, y) 0.10 -> 0.05 at 300 epochs)
  extra_queries: 5000
  # the KDE bandwidth of the score targets times 0.6: less smoothing bias (measured before
  # the score targets' fix of 2026-12-24, with 20000 particles: 0.7 gave energy ratio (x, y)
  # 0.0111 and cov error 0.70; 0.4 with 5000 particles gave 0.0243, and 0.25% of the
  # particles put back from a disc)
  bandwidth_scale: 0.6
  # the KDE of the score targets as it was before the default renormalised it at the walls
  # (train.walls: auto); the results in the README were measured so (docs/results.md has
  # this problem with the default too)
  walls: none
  loss: energy                  # Algorithm 1 only: the energy distance, far better than KDE-KL
  # with `--set train.algorithm=kl`: Algorithm 1 starts from the score network above (fitted
  # first, with the options outside this block), then 120 backpropagated 200-step rollouts
  # (~1.9 s each) at a 30x smaller learning rate: energy ratio (x, y) 0.0027, cov error (x, y)
  # 0.11 with the rollout's handover below (0.0046 and 0.65 without it), 421 s. From random
  # weights, 300 epochs at lr 3e-3 (what fits in 10 minutes) reached 0.021 and 0.86 (0.038 and
  # 1.93 without the handover). Measured from the score network of 20000 particles and 1500
  # epochs; not measured since
  kl: {init: score, epochs: 120, lr: 1.0e-4}
# The rollout (what `auto` gives at obstacles since 2026-12-25; this file set it until then):
# 400 rk4 steps, not horizon / dt = 200: with 200, 0.05% to 0.10% of the particles had to be
# put back from a disc (one, held on a disc's outer cap, crossed it in the last step, where the
# field is strongest); with 400, and the obstacle guard's rate doubled with them, none.
# The handover, rollout.handover 0.1: where the forward density at T - t is below 0.1 times the
# uniform p_n (behind the discs, far from the target late in the rollout) the law blends into the KDE field at kernel
# 0.35, a network's weak spot: the 74 of 2000 particles the network left more than 1.5 from the
# origin come home, and the covariance error (x, y) goes from 0.50 to 0.13 with `score`
# (energy ratio 0.0070 -> 0.0058), from 0.65 to 0.11 with `kl`; one particle of 2000 put back
# from a disc in each (none without it; 2 of 2000 with rollout.seed 2; all measured with 20000
# forward particles). The rollout took 278 s instead of 24 s on a 2-core VM (110 s since its
# screen adds the kernels in tiers, 2026-12-23; 26 s with the 8000 particles' densities,
# 2026-12-24). The README has the variants (level, kernel, seeds)
report: {plot: [x, y]}
