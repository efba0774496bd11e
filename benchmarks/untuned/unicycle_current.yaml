description: Unicycle crossing a river whose current pushes it downstream, to a dock.
states: [x, y, theta]
controls: [v, w]
parameters: {c: 0.3}
dynamics:
  xdot: [v*cos(theta) + c, v*sin(theta), w]
domain:
  box: {x: [-3, 3], y: [-3, 3], theta: [-pi, pi]}
  periodic: [theta]
target:
  gaussian: {mean: [0, 1.5, 0], cov: [0.05, 0.05, 0.1]}
horizon: 3
dt: 0.05
