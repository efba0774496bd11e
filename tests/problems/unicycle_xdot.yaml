# problems/unicycle.yaml with the dynamics written as xdot (same system).
description: The shipped unicycle, dynamics written as one right-hand side.
states: [x, y, theta]
controls: [v, omega]
dynamics:
  xdot: [v*cos(theta), v*sin(theta), omega]
domain:
  box: {x: [-3, 3], y: [-3, 3], theta: [-pi, pi]}
  periodic: [theta]
target:
  gaussian: {mean: [0, 0, 0], cov: 0.2}
noise: {uniform: {}}
horizon: 5.0
dt: 0.05
forward: {substeps: 4, spacing: dense_start}
train:
  algorithm: score
rollout: {particles: 2000}
report: {plot: [x, y]}
