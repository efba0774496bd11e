description: point robot with bounded speed around a ball, to a uniform box
states: [x, y]
controls: {vx: 1.5, vy: [-1, 2]}
dynamics:
  inputs:
    vx: [1, 0]
    vy: [0, 1]
domain:
  box: {x: [-3, 3], y: [-3, 3]}
obstacles:
  - {ball: {center: {x: 0, y: 0}, radius: 1}}
target:
  uniform: {box: {x: [1.5, 2.5], y: [1.5, 2.5]}}
horizon: 5
dt: 0.05
