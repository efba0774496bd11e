description: A plane with a rational input field, to a Gaussian.
states: [x, y]
controls: [u, v]
dynamics:
  inputs:
    u: [1 / (1 + x**2), 0]
    v: [0, exp(-y**2 / 4)]
domain:
  box: {x: [-2, 2], y: [-2, 2]}
target: {gaussian: {mean: [0.5, -0.5], cov: 0.04}}
horizon: 5.0
dt: 0.05
