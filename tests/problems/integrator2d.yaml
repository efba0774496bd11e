# A fully actuated 2-D integrator on a box: the smallest bounded problem.
description: xdot = u on [-1, 1]^2, from uniform noise to a small Gaussian at the origin.
states: [x, y]
controls: [ux, uy]
dynamics:
  inputs:
    ux: [1, 0]
    uy: [0, 1]
domain:
  box: {x: [-1, 1], y: [-1, 1]}
target: {gaussian: {mean: [0, 0], cov: 0.05}}
horizon: 1.0
dt: 0.05
forward: {particles: 200, snapshots: 5}
# the KDE as it was before train.walls renormalised it at the walls: the tests on this file were calibrated so
train: {algorithm: kde, walls: none}
rollout: {particles: 200, steps: 20}
