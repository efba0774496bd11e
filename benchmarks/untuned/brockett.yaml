description: Brockett's nonholonomic integrator to a Gaussian at the origin.
states: [x, y, z]
controls: [u, v]
dynamics:
  inputs:
    u: [1, 0, -y]
    v: [0, 1, x]
domain:
  box: {x: [-2, 2], y: [-2, 2], z: [-2, 2]}
target:
  gaussian: {mean: [0, 0, 0], cov: 0.1}
horizon: 5.0
dt: 0.05
