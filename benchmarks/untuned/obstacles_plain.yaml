description: The shipped obstacle unicycle with no tuning keys.
states: [x, y, theta]
controls: [v, omega]
dynamics:
  inputs:
    v: [cos(theta), sin(theta), 0]
    omega: [0, 0, 1]
domain:
  box: {x: [-3, 3], y: [-3, 3], theta: [-pi, pi]}
  periodic: [theta]
obstacles:
  - {ball: {center: {x: 0, y: 1.8}, radius: 0.6}}
  - {ball: {center: {x: 0, y: -1.8}, radius: 0.6}}
target:
  gaussian: {mean: [0, 0, 0], cov: 0.2}
horizon: 10.0
dt: 0.05
report: {plot: [x, y]}
