description: Kinematic car with steering, from anywhere to a Gaussian at the centre.
states: [x, y, theta, phi]
controls: [v, w]
parameters: {L: 0.5}
dynamics:
  inputs:
    v: [cos(theta), sin(theta), tan(phi)/L, 0]
    w: [0, 0, 0, 1]
domain:
  box: {x: [-3, 3], y: [-3, 3], theta: [-pi, pi], phi: [-0.6, 0.6]}
  periodic: [theta]
target:
  gaussian: {mean: [0, 0, 0, 0], cov: [0.2, 0.2, 0.2, 0.02]}
horizon: 5.0
dt: 0.05
