description: Unicycle that can only drive forward (v in [0, 1.5]), to a Gaussian at the centre.
states: [x, y, theta]
controls: {v: [0, 1.5], omega: 3}
dynamics:
  inputs:
    v: [cos(theta), sin(theta), 0]
    omega: [0, 0, 1]
domain:
  box: {x: [-3, 3], y: [-3, 3], theta: [-pi, pi]}
  periodic: [theta]
target:
  gaussian: {mean: [0, 0, 0], cov: 0.2}
horizon: 5.0
dt: 0.05
