# Point robots on a square field with a box in its middle, steered from anywhere on the field
# to a Gaussian behind the box. No stage option: every size is the default's, and `auto` picks
# Algorithm 2 with score targets renormalised at the walls and the box (`diffplan status`).
#
# The horizon is the one thing set by what the tool said: at 5 the forward stage warned that
# p^f_T had not reached the uniform noise (the box slows the spread into its lee; energy
# distance 0.19 of the target's, threshold 0.1) and named a horizon of about 12. With 12, over
# seeds 0-4: energy ratio 0.0021 to 0.0052, covariance error 0.11 to 0.28, none inside the box
# and none put back from it (docs/results.md#steps-retaken-round-an-obstacle-2026-12-25).
description: >-
  Fully actuated point robots (xdot = u) on [-3, 3]^2 around a 0.8 x 3 box, from uniform
  noise to an anisotropic Gaussian right of the box.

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

target:
  gaussian: {mean: [1.6, 0], cov: [0.1, 0.2]}

horizon: 12.0
dt: 0.05
