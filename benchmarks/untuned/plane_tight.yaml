description: Fully actuated point robots in an open square, to a tight Gaussian (std 0.1) off the centre.
states: [x, y]
controls: [ux, uy]
dynamics:
  inputs:
    ux: [1, 0]
    uy: [0, 1]
domain:
  box: {x: [-2, 2], y: [-2, 2]}
target: {gaussian: {mean: [0.8, -0.5], cov: 0.01}}
horizon: 5.0
dt: 0.05
