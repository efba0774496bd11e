# A bad file for golden error tests: a negative obstacle radius.
states: [x, y]
controls: [ux, uy]
dynamics:
  inputs:
    ux: [1, 0]
    uy: [0, 1]
domain:
  box: {x: [-1, 1], y: [-1, 1]}
target: {gaussian: {mean: [0, 0], cov: 0.05}}
horizon: 1.0
dt: 0.05
obstacles:
  - {ball: {center: {x: 0.5}, radius: -0.5}}
