description: Unicycle around a box obstacle to an off-centre, anisotropic Gaussian.
states: [x, y, theta]
controls: [v, omega]
dynamics:
  xdot: [v*cos(theta), v*sin(theta), omega]
domain:
  box: {x: [-3, 3], y: [-3, 3], theta: [-pi, pi]}
  periodic: [theta]
obstacles:
  - {box: {lower: {x: -0.5, y: -1.5}, upper: {x: 0.5, y: 1.5}}}
target:
  gaussian: {mean: [1.5, 0.5, 0], cov: [0.15, 0.3, 0.3]}
horizon: 8.0
dt: 0.05
