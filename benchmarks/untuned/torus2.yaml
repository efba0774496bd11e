description: Two joint angles that both wrap around, pushed by two coupled inputs, to a Gaussian near zero.
states: [a, b]
controls: [u1, u2]
dynamics:
  inputs:
    u1: [1, 0.5*cos(a)]
    u2: [0, 1]
domain:
  box: {a: [-pi, pi], b: [-pi, pi]}
  periodic: [a, b]
target:
  gaussian: {mean: [0.5, -0.5], cov: [0.1, 0.2]}
horizon: 5.0
dt: 0.05
