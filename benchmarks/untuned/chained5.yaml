description: >-
  The five-dimensional chained form of problems/five_d_bilinear.yaml (x1' = u1, x2' = u2,
  x3' = x2 u1, x4' = x3 u1, x5' = x4 u1) with no stage options: from anywhere on (-4, 4)^5 to
  N(0, 0.5 I). Its input fields span R^5 only with Lie brackets of depth 4.
states: [x1, x2, x3, x4, x5]
controls: [u1, u2]
dynamics:
  xdot: [u1, u2, x2*u1, x3*u1, x4*u1]
domain:
  box: {x1: [-4, 4], x2: [-4, 4], x3: [-4, 4], x4: [-4, 4], x5: [-4, 4]}
target:
  gaussian: {mean: [0, 0, 0, 0, 0], cov: 0.5}
horizon: 6.0
dt: 0.05
