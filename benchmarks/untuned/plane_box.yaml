description: Point robots on a field with a box in the middle, from anywhere to a Gaussian behind it.
states: [x, y]
controls: [ux, uy]
dynamics:
  inputs:
    ux: [1, 0]
    uy: [0, 1]
domain:
  box: {x: [-3, 3], y: [-3, 3]}
obstacles:
  - {box: {lower: {x: -0.4, y: -1.5}, upper: {x: 0.4, y: 1.5}}}
target: {gaussian: {mean: [1.6, 0], cov: [0.1, 0.2]}}
horizon: 5.0
dt: 0.05
