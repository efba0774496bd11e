description: Fully actuated plane, uniform noise to a two-mode Gaussian mixture.
states: [x, y]
controls: [ux, uy]
dynamics:
  inputs:
    ux: [1, 0]
    uy: [0, 1]
domain:
  box: {x: [-2, 2], y: [-2, 2]}
target:
  mixture:
    - {weight: 0.5, mean: [-1, 0], cov: 0.05}
    - {weight: 0.5, mean: [1, 0.5], cov: 0.05}
horizon: 5.0
dt: 0.05
