description: Double integrator on the whole plane, from its forward law to a Gaussian at rest.
states: [q, p]
controls: [u]
dynamics:
  drift: [p, 0]
  inputs:
    u: [0, 1]
domain: {unbounded: true}
target: {gaussian: {mean: [1, 0], cov: 0.05}}
horizon: 3.0
dt: 0.05
