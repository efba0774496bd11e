description: Unicycle whose heading runs over [0, 2 pi), parked facing east (a heading across the seam).
states: [x, y, theta]
controls: [v, w]
dynamics:
  inputs:
    v: [cos(theta), sin(theta), 0]
    w: [0, 0, 1]
domain:
  box: {x: [-2, 2], y: [-2, 2], theta: [0, 2*pi]}
  periodic: [theta]
target:
  gaussian: {mean: [0.5, 0, 0], cov: [0.1, 0.1, 0.1]}
horizon: 5
dt: 0.05
