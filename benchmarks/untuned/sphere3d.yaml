description: Point robots in 3-D around a sphere.
states: [x, y, z]
controls: [ux, uy, uz]
dynamics:
  inputs:
    ux: [1, 0, 0]
    uy: [0, 1, 0]
    uz: [0, 0, 1]
domain:
  box: {x: [-2, 2], y: [-2, 2], z: [-2, 2]}
obstacles:
  - {ball: {center: {x: 0, y: 0, z: 0}, radius: 0.7}}
target: {gaussian: {mean: [1.3, 1.3, 1.3], cov: 0.04}}
horizon: 5.0
dt: 0.05
