description: Fully actuated plane on a large field, to a small Gaussian.
states: [x, y]
controls: [ux, uy]
dynamics:
  inputs:
    ux: [1, 0]
    uy: [0, 1]
domain:
  box: {x: [-20, 20], y: [-20, 20]}
target:
  gaussian: {mean: [5, 5], cov: 0.05}
horizon: 5.0
dt: 0.05
