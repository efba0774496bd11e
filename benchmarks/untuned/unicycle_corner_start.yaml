states: [x, y, theta]
controls: [v, omega]
dynamics:
  inputs:
    v: [cos(theta), sin(theta), 0]
    omega: [0, 0, 1]
domain:
  box: {x: [-3, 3], y: [-3, 3], theta: [-pi, pi]}
  periodic: [theta]
target:
  gaussian: {mean: [0, 0, 0], cov: 0.2}
start:
  gaussian: {mean: [-2, -2, 0], cov: [0.1, 0.1, 0.2]}
horizon: 5.0
dt: 0.05
