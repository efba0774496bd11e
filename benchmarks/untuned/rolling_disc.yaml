description: Rolling disc on the plane, position, heading and wheel angle.
states: [x, y, th, ph]
controls: [v, w]
parameters: {r: 0.3}
dynamics:
  inputs:
    v: [r*cos(th), r*sin(th), 0, 1]
    w: [0, 0, 1, 0]
domain:
  box: {x: [-2, 2], y: [-2, 2], th: [-pi, pi], ph: [-pi, pi]}
  periodic: [th, ph]
target:
  gaussian: {mean: [0.5, 0.5, 0, 0], cov: [0.05, 0.05, 0.1, 0.5]}
horizon: 5
dt: 0.05
