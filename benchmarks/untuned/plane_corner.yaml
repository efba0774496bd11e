description: Fully actuated point robots in an open square, to a Gaussian near its far corner.
states: [x, y]
controls: [ux, uy]
dynamics:
  inputs:
    ux: [1, 0]
    uy: [0, 1]
domain:
  box: {x: [0, 4], y: [0, 4]}
target: {gaussian: {mean: [3.4, 3.4], cov: 0.03}}
horizon: 5.0
dt: 0.05
