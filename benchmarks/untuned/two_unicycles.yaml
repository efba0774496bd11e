description: Two unicycles as one 6-D system, each to its own Gaussian.
states: [x1, y1, th1, x2, y2, th2]
controls: [v1, w1, v2, w2]
dynamics:
  inputs:
    v1: [cos(th1), sin(th1), 0, 0, 0, 0]
    w1: [0, 0, 1, 0, 0, 0]
    v2: [0, 0, 0, cos(th2), sin(th2), 0]
    w2: [0, 0, 0, 0, 0, 1]
domain:
  box: {x1: [-3, 3], y1: [-3, 3], th1: [-pi, pi], x2: [-3, 3], y2: [-3, 3], th2: [-pi, pi]}
  periodic: [th1, th2]
target:
  gaussian: {mean: [-1, 0, 0, 1, 0, 0], cov: 0.2}
horizon: 5.0
dt: 0.05
