description: Two wrapping angles with a disc obstacle across the seam at a = pi.
states: [a, b]
controls: [u1, u2]
parameters: {r: 0.6}
dynamics:
  inputs:
    u1: [1, 0]
    u2: [0, 1]
domain:
  box: {a: [-pi, pi], b: [-pi, pi]}
  periodic: [a, b]
obstacles:
  - {ball: {center: {a: 3.0, b: 0.0}, radius: r}}
target:
  gaussian: {mean: [-2.2, 0.0], cov: 0.1}
horizon: 5.0
dt: 0.05
