description: Unicycles to two parking spots, one facing east and one facing north.
states: [x, y, theta]
controls: [v, w]
dynamics:
  inputs:
    v: [cos(theta), sin(theta), 0]
    w: [0, 0, 1]
domain:
  box: {x: [-3, 3], y: [-3, 3], theta: [-pi, pi]}
  periodic: [theta]
target:
  mixture:
    - {weight: 2, mean: [-1.5, 0, 0], cov: [0.05, 0.05, 0.05]}
    - {weight: 1, mean: [1.5, 1, 1.5708], cov: [0.1, 0.02, 0.05]}
horizon: 5
dt: 0.05
