description: Van der Pol oscillator with a force input, from its own spread to a Gaussian at rest.
states: [x, v]
controls: [f]
dynamics:
  drift: [v, -x + (1 - x**2)*v]
  inputs:
    f: [0, 1]
domain:
  unbounded: true
target:
  gaussian: {mean: [0, 0], cov: 0.05}
horizon: 5.0
dt: 0.05
