# Point robots in a 4 x 4 room split by a wall that leaves one passage 0.6 wide, steered from
# anywhere in the room, both halves, to a Gaussian just beyond the passage: the left half's
# particles have to find the gap. No stage option: every size is the default's, and `auto` picks
# Algorithm 2 with score targets renormalised at the walls and the wall's two boxes
# (`diffplan status problems/room.yaml`).
#
# The horizon is the one thing set by what the tool said: at 5 the forward stage warned that
# p^f_T had not reached the uniform noise (the passage slows the spread from one half into the
# other) and named a horizon of about 12. With 12, over seeds 0-4: energy ratio 0.015 to 0.024,
# covariance error 0.15 to 0.29, none inside the wall and none put back from it
# (docs/results.md#steps-retaken-round-an-obstacle-2026-12-25).
description: >-
  Fully actuated point robots (xdot = u) in the room [0, 4]^2, split at x = 2 by a wall 0.4
  thick with a passage for y in [1.7, 2.3], from uniform noise to a Gaussian beyond the passage.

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

target:
  gaussian: {mean: [3.0, 2.0], cov: [0.1, 0.2]}

horizon: 12.0
dt: 0.05
