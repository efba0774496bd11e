description: Two wrapping angles, from a blob at the seam to a Gaussian at the middle.
states: [a, b]
controls: [u1, u2]
dynamics:
  inputs:
    u1: [1, 0.5*cos(a)]
    u2: [0, 1]
domain:
  box: {a: [-pi, pi], b: [-pi, pi]}
  periodic: [a, b]
start:
  gaussian: {mean: [3.0, 3.0], cov: 0.05}
target:
  gaussian: {mean: [0.0, 0.0], cov: 0.1}
horizon: 5.0
dt: 0.05
