description: A unicycle pulling a trailer on a hitch of length 0.5, from anywhere to a Gaussian at the centre, trailer aligned.
states: [x, y, th, th1]
controls: [v, w]
parameters: {d: 0.5}
dynamics:
  inputs:
    v: [cos(th), sin(th), 0, sin(th - th1)/d]
    w: [0, 0, 1, 0]
domain:
  box: {x: [-3, 3], y: [-3, 3], th: [-pi, pi], th1: [-pi, pi]}
  periodic: [th, th1]
target:
  gaussian: {mean: [0, 0, 0, 0], cov: [0.2, 0.2, 0.2, 0.2]}
horizon: 5.0
dt: 0.05
