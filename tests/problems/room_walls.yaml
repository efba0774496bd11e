# The under-mixed room of the forward mixing check: a fully actuated point robot in a room
# split by two staggered walls, target in the far corner. At horizon 5 the forward law is
# still behind the walls (energy ratio to p_n well above the threshold); it mixes by 20.
description: xdot = u in [0, 4]^2 with two staggered walls, from uniform noise to the corner (0.4, 0.4).
states: [x, y]
controls: [ux, uy]
dynamics:
  inputs:
    ux: [1, 0]
    uy: [0, 1]
domain:
  box: {x: [0, 4], y: [0, 4]}
obstacles:
  - {box: {lower: {x: 1.2, y: 0.0}, upper: {x: 1.5, y: 3.2}}}
  - {box: {lower: {x: 2.5, y: 0.8}, upper: {x: 2.8, y: 4.0}}}
target: {gaussian: {mean: [0.4, 0.4], cov: 0.02}}
noise: {uniform: {}}
horizon: 5.0
dt: 0.05
forward: {particles: 1000, snapshots: 21}
train: {algorithm: kde}
rollout: {particles: 200, steps: 20}
