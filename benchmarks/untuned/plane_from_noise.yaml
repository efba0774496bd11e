states: [x, y]
controls: [u1, u2]
dynamics:
  inputs:
    u1: [1, 0]
    u2: [0, 1]
domain:
  box: {x: [-3, 3], y: [-3, 3]}
target:
  gaussian: {mean: [0, 0], cov: 0.2}
horizon: 5.0
dt: 0.05
rollout: {particles: 500}
