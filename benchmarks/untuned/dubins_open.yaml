description: Dubins-like car at unit forward speed, steering only, on the open plane (R^3).
states: [x, y, theta]
controls: [w]
dynamics:
  drift: [cos(theta), sin(theta), 0]
  inputs:
    w: [0, 0, 1]
domain:
  unbounded: true
target:
  gaussian: {mean: [0, 0, 0], cov: [0.3, 0.3, 0.3]}
horizon: 5.0
dt: 0.05
