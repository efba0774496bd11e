description: Chained form in 4-D (a car-like system), Gaussian at the origin.
states: [x1, x2, x3, x4]
controls: [u1, u2]
dynamics:
  inputs:
    u1: [1, 0, x2, x3]
    u2: [0, 1, 0, 0]
domain:
  box: {x1: [-2, 2], x2: [-2, 2], x3: [-2, 2], x4: [-2, 2]}
target: {gaussian: {mean: [0, 0, 0, 0], cov: 0.1}}
horizon: 5.0
dt: 0.05
