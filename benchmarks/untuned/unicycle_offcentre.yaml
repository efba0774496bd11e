description: Unicycle with a speed bound, to a Gaussian off-centre with a heading.
states: [x, y, th]
controls: [v, w]
dynamics:
  inputs:
    v: [cos(th), sin(th), 0]
    w: [0, 0, 1]
domain:
  box: {x: [-3, 3], y: [-3, 3], th: [-pi, pi]}
  periodic: [th]
target: {gaussian: {mean: [1, -1, 0.5], cov: [0.1, 0.1, 0.1]}}
horizon: 5.0
dt: 0.05
