description: Unicycle with bounded speed and turn rate, to a ring given as samples.
states: [x, y, theta]
controls: {v: 2, omega: [-3, 3]}
dynamics:
  xdot: [v*cos(theta), v*sin(theta), omega]
domain:
  box: {x: [-3, 3], y: [-3, 3], theta: [-pi, pi]}
  periodic: [theta]
target:
  samples: ring.csv
horizon: 6.0
dt: 0.05
