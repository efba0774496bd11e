description: Fully actuated plane, |u| <= 3, from two clusters to a uniform square.
states: [x, y]
controls: [ux, uy]
control_norm: 3
dynamics:
  inputs:
    ux: [1, 0]
    uy: [0, 1]
domain:
  box: {x: [-3, 3], y: [-3, 3]}
start:
  mixture:
    - {weight: 0.5, mean: [-2, -2], cov: 0.05}
    - {weight: 0.5, mean: [-2, 2], cov: 0.05}
target:
  uniform: {box: {x: [1, 2], y: [-0.5, 0.5]}}
horizon: 5.0
dt: 0.05
