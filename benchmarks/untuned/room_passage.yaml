description: Point robots in a room whose wall leaves one narrow passage, to the far corner.
states: [x, y]
controls: [ux, uy]
dynamics:
  inputs:
    ux: [1, 0]
    uy: [0, 1]
domain:
  box: {x: [0, 4], y: [0, 4]}
obstacles:
  - {box: {lower: {x: 1.8, y: 0.0}, upper: {x: 2.2, y: 1.7}}}
  - {box: {lower: {x: 1.8, y: 2.3}, upper: {x: 2.2, y: 4.0}}}
target: {gaussian: {mean: [3.4, 3.4], cov: 0.03}}
horizon: 5.0
dt: 0.05
