# A point robot in a yard with a pond and a shed; written from docs/problem-format.md only.
description: Fully actuated point robot, disc and box obstacles, target in a corner.
states: [px, py]
controls: [vx, vy]
dynamics:
  inputs:
    vx: [1, 0]
    vy: [0, 1]
domain:
  box: {px: [-2, 2], py: [-2, 2]}
obstacles:
  - {ball: {center: {px: 0.3, py: 0.2}, radius: 0.5}}
  - {box: {lower: {px: -1.2, py: -1.5}, upper: {px: -0.6, py: -0.4}}}
target:
  gaussian: {mean: [1.3, 1.2], cov: 0.04}
noise: {uniform: {}}
horizon: 4.0
dt: 0.05
rollout: {handover: 0.1}
